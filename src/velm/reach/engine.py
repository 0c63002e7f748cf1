"""Closed-loop reachability: s_{t+1} in f(s_t, clip(K_t s_t + b_t, low, high)) + [-eps, eps].

The set at step t is represented as ``X_t = { p_t(z) + G_t e : z in [-1,1]^n, e in [-1,1]^(Q n) }``:

* ``p_t`` is a vector polynomial (order k) over the normalised initial-set variables z (the initial box is
  ``c + r z``), computed by running the compiled TM program of f on ``p_{t-1}``;
* ``G_t e`` is the symbolic remainder (Flow*/POLAR): a queue of at most Q boxes J_i, each carried through
  the point matrices Phi of the later steps instead of being re-boxed. Per step,

      f(p + d, sat(K(p + d) + b)) - f(p, sat(Kp + b)) = A d,  A in Jx + Ju Lambda K  (mean value theorem)

  with Jx, Ju interval Jacobians of f over the whole step set and Lambda in [0, 1] the slope of the
  saturation (1 where it is inactive on the whole set, 0 where it is saturated on one side). With
  Phi = mid(A): A d in Phi d + rad(A)|d|, so G_{t+1} = [Phi G_t, diag(r)] where r collects the TM
  remainder of f(p), rad(A) |G_t| 1, eps and the rounding error of the product Phi G_t.

When the queue is full the oldest block is boxed and absorbed into the new one. Sound state clipping: an
element whose set leaves the clip box is re-expressed as one TM, clipped (see ``Basis.clip``) and its queue
restarted. See docs/soundness.md for the full argument.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Sequence

import numpy as np
import sympy

from velm.errors import ReachError
from velm.interval import Interval, eval_sympy, next_down, next_up
from velm.reach import jit
from velm.reach.program import Program, compile_program, run_interval, run_tm, run_tm_stacked
from velm.reach.tm import TM, Basis, basis
from velm.rounding import U, gamma

__all__ = ["ReachResult", "BatchReachResult", "StepTM", "CompiledModel", "compile_model", "reach", "reach_batch"]

log = logging.getLogger(__name__)
_sum = np.add.reduce


def _all(x: np.ndarray) -> bool:
    return bool(np.logical_and.reduce(x, axis=None))


def _any(x: np.ndarray) -> bool:
    return bool(np.logical_or.reduce(x, axis=None))

OK = "ok"
DIVERGED = "diverged"
DENOM = "denominator may vanish"


# ----------------------------------------------------------------------------------------- results
@dataclass
class StepTM:
    """The set at one step: ``{ coef(z) + [-rad, rad] }`` over z in [-1,1]^n, with x0 = center + scale * z
    (scale is 0 along a side where the initial box is a point)."""

    coef: np.ndarray  # (n, N)
    rad: np.ndarray  # (n,) box radius of the symbolic remainder
    exponents: np.ndarray  # (N, n)
    center: np.ndarray
    scale: np.ndarray


@dataclass
class ReachResult:
    boxes: np.ndarray
    status: str
    failed_step: int | None
    seconds: float
    atom_upper: np.ndarray | None = None
    step_loss: np.ndarray | None = None
    loss: float | None = None
    tms: list[StepTM] | None = None
    parts: int = 1

    @property
    def ok(self) -> bool:
        return self.status == OK


@dataclass
class BatchReachResult:
    boxes: np.ndarray
    status: list[str]
    failed_step: list[int | None]
    seconds: float
    loss: np.ndarray | None = None
    step_loss: np.ndarray | None = None
    atom_upper: np.ndarray | None = None
    tms: list[list[StepTM]] | None = None

    def __len__(self) -> int:
        return len(self.status)

    def item(self, i: int) -> ReachResult:
        return ReachResult(
            boxes=self.boxes[i], status=self.status[i], failed_step=self.failed_step[i], seconds=self.seconds,
            atom_upper=None if self.atom_upper is None else self.atom_upper[i],
            step_loss=None if self.step_loss is None else self.step_loss[i],
            loss=None if self.loss is None else float(self.loss[i]),
            tms=None if self.tms is None else self.tms[i],
        )


# ----------------------------------------------------------------------------------------- compile
@dataclass
class CompiledModel:
    n: int
    m: int
    f: Program
    jac: Program | None
    jac_entries: list[tuple[int, int]]  # (row, column over state+action) per jac output
    const_jac_lo: np.ndarray  # (n, n+m) constant entries (0 where not constant)
    const_jac_hi: np.ndarray


@lru_cache(maxsize=128)
def _compile_cached(exprs: tuple, symbols: tuple, n: int, jacobian: tuple | None = None) -> CompiledModel:
    m = len(symbols) - n
    f = compile_program(list(exprs), list(symbols), linear_head=True)
    entries, jexprs = [], []
    clo = np.zeros((n, n + m))
    chi = np.zeros((n, n + m))
    for i, e in enumerate(exprs):
        for j, s in enumerate(symbols):
            d = sympy.diff(e, s) if jacobian is None else jacobian[i][j]
            if d == 0:
                continue
            if not d.free_symbols:
                iv = eval_sympy(d, {})
                clo[i, j], chi[i, j] = float(iv.lo), float(iv.hi)
            else:
                entries.append((i, j))
                jexprs.append(d)
    jac = compile_program(jexprs, list(symbols)) if jexprs else None
    return CompiledModel(n, m, f, jac, entries, clo, chi)


def compile_model(model: Any) -> CompiledModel:
    """Compile a SymbolicModel's expressions and their Jacobian once (cached on the expressions).

    A model may carry its exact Jacobian as ``model._jacobian = (exprs, symbols, rows)`` (n rows of sympy
    expressions over its states and actions), as the models in modal coordinates do (``velm.control.coords``:
    the chain rule through the rational change of coordinates); it is used only while the model's expressions
    and symbols are those very objects, otherwise sympy differentiates the expressions."""
    syms = tuple(model.symbols)
    exprs = tuple(model.exprs)
    jac = getattr(model, "_jacobian", None)
    if jac is not None:
        j_exprs, j_syms, rows = jac
        same = len(j_exprs) == len(exprs) and len(j_syms) == len(syms) and \
            all(a is b for a, b in zip(j_exprs, exprs)) and all(a is b for a, b in zip(j_syms, syms))
        jac = rows if same else None
    return _compile_cached(exprs, syms, model.n_state, jac)


@lru_cache(maxsize=64)
def _compile_atom(expr: sympy.Expr, symbols: tuple) -> Program:
    return compile_program([expr], list(symbols))


@lru_cache(maxsize=256)
def _linear_atom_tables(atoms: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoints, radii and constant upper bounds enclosing the exact coefficients of linear atoms."""
    A_iv = [[_exact_interval(c) for c in coeffs] for coeffs, _ in atoms]
    Am = np.array([[float(c.mid) for c in row] for row in A_iv])
    Ar = np.array([[float(c.rad) if c.hi != c.lo else 0.0 for c in row] for row in A_iv])
    c_hi = np.array([float(_exact_interval(const).hi) for _, const in atoms])
    return Am, Ar, c_hi


def _exact_interval(x: Any) -> Interval:
    if isinstance(x, sympy.Basic):
        return eval_sympy(x, {})
    from fractions import Fraction

    if isinstance(x, (int, Fraction)):
        return Interval.from_number(x)
    return Interval.from_number(float(x))


# ----------------------------------------------------------------------------------------- helpers
def split_box(box: Any, parts_per_dim: int | Sequence[int]) -> np.ndarray:
    """Split a box (n, 2) into a grid of sub-boxes (P, n, 2) that cover it (shared faces are kept)."""
    box = np.asarray(box, dtype=float)
    n = box.shape[0]
    parts = np.broadcast_to(np.asarray(parts_per_dim, dtype=int), (n,))
    if np.any(parts < 1):
        raise ReachError(f"parts_per_dim must be >= 1, got {parts_per_dim}")
    edges = []
    for i in range(n):
        e = np.linspace(box[i, 0], box[i, 1], parts[i] + 1)
        e[0], e[-1] = box[i, 0], box[i, 1]
        edges.append(np.stack([e[:-1], e[1:]], axis=-1))
    combos = itertools.product(*[range(int(k)) for k in parts])
    return np.array([[edges[i][c[i]] for i in range(n)] for c in combos], dtype=float)


def _inside(R: Interval, Ub: Interval, region: tuple, m: int) -> bool:
    ok = _all((R.lo >= region[0]) & (R.hi <= region[1]))  # NaN: not inside
    if ok and m:
        ok = _all((Ub.lo >= region[2]) & (Ub.hi <= region[3]))
    return ok


def _eval_jacobian(cm: "CompiledModel", R: Interval, Ub: Interval, low, high, Jlo, Jhi, pad: float,
                   shift_R=None, shift_U=None, use_jit: bool = False):
    """Fill the dynamic entries of Jlo/Jhi with interval derivatives over R x Ub padded by ``pad`` times its
    width and stretched by ``shift`` = (lo, hi) moves (the expected drift and growth of the sets over the next
    steps), so that later
    steps can reuse it. Falls back to the unpadded region when the padded one would contain a vanishing
    denominator. Returns the region used and the may-vanish mask."""
    def padded(iv: Interval, shift, lo_b=None, hi_b=None) -> Interval:
        w = iv.hi - iv.lo
        extra = pad * w + pad * 1e-3 * (1.0 + np.abs(iv.lo) + np.abs(iv.hi))
        lo, hi = iv.lo - extra, iv.hi + extra
        if shift is not None:
            lo = np.minimum(lo, lo + shift[0])
            hi = np.maximum(hi, hi + shift[1])
        lo, hi = next_down(lo), next_up(hi)
        if lo_b is not None:
            lo, hi = np.maximum(lo, lo_b), np.minimum(hi, hi_b)
        # any region containing R x Ub is sound; keep R x Ub itself if the arithmetic went wrong
        lo = np.where(lo <= iv.lo, lo, iv.lo)
        hi = np.where(hi >= iv.hi, hi, iv.hi)
        return Interval._raw(lo, hi)

    n, m = cm.n, cm.m
    for attempt in (0, 1):
        Rp = padded(R, shift_R) if attempt == 0 and pad > 0 else R
        Up = padded(Ub, shift_U, low, high) if attempt == 0 and pad > 0 and m else Ub
        if use_jit:  # the same interval program, compiled (velm.reach.jit.run_interval_program)
            rows, cols = _jac_index(cm)
            xlo = np.concatenate([Rp.lo, Up.lo], axis=1) if m else np.ascontiguousarray(Rp.lo)
            xhi = np.concatenate([Rp.hi, Up.hi], axis=1) if m else np.ascontiguousarray(Rp.hi)
            jbad = jit.run_interval_program(*jit.encode_program(cm.jac), xlo, xhi, rows, cols, Jlo, Jhi)
            if _any(jbad) and attempt == 0 and pad > 0:
                continue
            return (Rp.lo, Rp.hi, Up.lo, Up.hi), jbad
        ins = [Rp[:, i] for i in range(n)] + [Up[:, j] for j in range(m)]
        jvals, jbad = run_interval(cm.jac, ins)
        if jbad.any() and attempt == 0 and pad > 0:
            continue
        for (i, j), iv in zip(cm.jac_entries, jvals):
            Jlo[:, i, j] = iv.lo
            Jhi[:, i, j] = iv.hi
        return (Rp.lo, Rp.hi, Up.lo, Up.hi), jbad
    raise AssertionError("unreachable")


def _jac_index(cm: "CompiledModel") -> tuple[np.ndarray, np.ndarray]:
    hit = getattr(cm, "_jac_index", None)
    if hit is None:
        hit = (np.array([i for i, _ in cm.jac_entries], dtype=np.int64),
               np.array([j for _, j in cm.jac_entries], dtype=np.int64))
        cm._jac_index = hit
    return hit


#: the Jacobian lookahead stretches each side of the region by at most this fraction of its width, which
#: bounds what it can cost in tightness (sets that move fast relative to their size re-evaluate instead)
JAC_STRETCH_MAX = 0.25


def _stretch(iv: Interval, prev: Interval, steps: float, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) shifts: ``steps`` times the last move of each endpoint, each at most ``cap`` times the width."""
    lim = cap * (iv.hi - iv.lo)
    return (np.maximum(steps * (iv.lo - prev.lo), -lim), np.minimum(steps * (iv.hi - prev.hi), lim))


def _matvec_up(A: np.ndarray, x: np.ndarray, Bs: Basis) -> np.ndarray:
    """Upper bound of A @ x for non-negative A (..., r, c) and x (..., c)."""
    return Bs.up((A @ x[..., None])[..., 0])


# ----------------------------------------------------------------------------------------- engine
def reach_batch(
    model: Any,
    K: Any,
    b: Any,
    low: Any,
    high: Any,
    init_boxes: Any,
    horizon: int,
    *,
    spec: Any = None,
    order: int = 4,
    cutoff: float = 1e-10,
    remainder_queue: int = 100,
    state_clip: tuple[Any, Any] | None = None,
    keep_tms: bool = False,
    t0: int = 0,
    divergence: float = 1e8,
    jac_pad: float = 0.02,
    jac_lookahead: float | None = None,
    rescale: bool = True,
) -> BatchReachResult:
    """Reachable-set enclosures for B controllers and/or B initial boxes in one vectorised computation.

    K: (B, H, m, n), b: (B, H, m); step t uses index min(t0 + t, H - 1). init_boxes: (n, 2) shared or
    (B, n, 2). Returns boxes (B, horizon + 1, n, 2); with ``spec`` also sound per-step atom upper bounds
    computed on the Taylor models, the per-step loss and the loss over steps 1..horizon.

    Tuning (every value is sound; see docs/soundness.md §6): ``jac_pad`` pads the box the interval Jacobian
    is evaluated on (relative to its width) and ``jac_lookahead`` stretches it by that many times the last
    step's move, so that later steps can reuse it (None: 4 for Jacobians with sin/cos/exp/division, else 0);
    ``rescale=True`` (the default) applies the cutoff in Flow*'s normalised units (relative to each state's
    range magnitude), ``False`` absolutely (§6a: otherwise the per-step normalisation is a no-op here).
    """
    with np.errstate(all="ignore"):
        return _reach_batch(model, K, b, low, high, init_boxes, horizon, spec=spec, order=order, cutoff=cutoff,
                            remainder_queue=remainder_queue, state_clip=state_clip, keep_tms=keep_tms, t0=t0,
                            divergence=divergence, jac_pad=jac_pad, jac_lookahead=jac_lookahead, rescale=rescale)


def _reach_batch(model, K, b, low, high, init_boxes, horizon, *, spec, order, cutoff, remainder_queue, state_clip,
                 keep_tms, t0, divergence, jac_pad, jac_lookahead, rescale) -> BatchReachResult:
    start = time.perf_counter()
    cm = compile_model(model)
    n, m = cm.n, cm.m
    K = np.asarray(K, dtype=float)
    b = np.asarray(b, dtype=float)
    if K.ndim == 3:
        K = K[None]
    if b.ndim == 2:
        b = b[None]
    if K.ndim != 4 or K.shape[2:] != (m, n):
        raise ReachError(f"K must have shape (B, H, {m}, {n}) for this model, got {K.shape}")
    Bn, Hk = K.shape[:2]
    if b.shape != (Bn, Hk, m):
        raise ReachError(f"b must have shape {(Bn, Hk, m)} to match K, got {b.shape}")
    boxes0 = np.asarray(init_boxes, dtype=float)
    if boxes0.shape == (n, 2):
        boxes0 = np.broadcast_to(boxes0, (Bn, n, 2))
    if boxes0.shape[1:] != (n, 2):
        raise ReachError(f"init_boxes must have shape ({n}, 2) or (B, {n}, 2), got {boxes0.shape}")
    if boxes0.shape[0] != Bn:
        if Bn == 1:
            Bn = boxes0.shape[0]
            K = np.broadcast_to(K, (Bn,) + K.shape[1:])
            b = np.broadcast_to(b, (Bn,) + b.shape[1:])
        else:
            raise ReachError(f"{boxes0.shape[0]} initial boxes for {Bn} controllers")
    if np.any(~np.isfinite(boxes0)) or np.any(boxes0[..., 0] > boxes0[..., 1]):
        raise ReachError("initial boxes must be finite with lo <= hi")
    if horizon < 0:
        raise ReachError("horizon must be >= 0")
    low = np.broadcast_to(np.asarray(low, dtype=float), (m,))
    high = np.broadcast_to(np.asarray(high, dtype=float), (m,))
    eps = np.asarray(model.eps, dtype=float)
    if jac_lookahead is None:  # stretch only Jacobians that are costly to evaluate (intrinsics, divisions)
        costly = cm.jac is not None and any(op.code in ("sin", "cos", "exp", "recip") for op in cm.jac.ops)
        jac_lookahead = 4.0 if costly else 0.0
    Q = max(1, int(remainder_queue))
    Bs = basis(n, order)
    N = Bs.N
    sym_state = tuple(model.symbols[:n])
    if state_clip is not None:
        clip_lo = np.broadcast_to(np.asarray(state_clip[0], dtype=float), (n,))
        clip_hi = np.broadcast_to(np.asarray(state_clip[1], dtype=float), (n,))

    # ---- spec preparation
    if spec is not None and tuple(getattr(spec, "names", model.state_names)) != tuple(model.state_names):
        raise ReachError(
            f"the spec is over the variables {tuple(spec.names)} but the model's states are "
            f"{tuple(model.state_names)}: parse the spec with the model's state names, in order"
        )
    atoms = list(spec.atoms) if spec is not None else []
    lin_idx = [i for i, a in enumerate(atoms) if a.linear]
    poly_idx = [i for i, a in enumerate(atoms) if not a.linear]
    if lin_idx:
        Am, Ar, c_hi = _linear_atom_tables(tuple((tuple(atoms[i].coeffs_exact), atoms[i].const_exact)
                                                for i in lin_idx))
        ar_any = bool(np.any(Ar))
    poly_progs = [_compile_atom(atoms[i].expr, sym_state) for i in poly_idx]
    use_jit = jit.enabled()
    if use_jit:
        enc = jit.encode_program(cm.f)
        tabs = jit.basis_tables(Bs)
        Ar_j = np.ascontiguousarray(Ar, dtype=float) if lin_idx else np.zeros((0, n))
        c_hi_j = np.ascontiguousarray(c_hi, dtype=float) if lin_idx else np.zeros(0)
        ar_any = bool(lin_idx) and ar_any
        eps_vec = np.ascontiguousarray(np.broadcast_to(eps, (n,)), dtype=float)
    atom_upper = np.full((Bn, horizon + 1, len(atoms)), np.inf) if atoms else None

    # ---- initial state: x = c + r z
    center = boxes0[..., 0] * 0.5 + boxes0[..., 1] * 0.5
    half = np.maximum(boxes0[..., 1] - center, center - boxes0[..., 0])
    # a difference rounds to 0 only when it is exactly 0 (gradual underflow): then the side is the point
    # c itself and its scale is 0 (no subnormal coefficients, which are slow in hardware)
    scale = np.where(half == 0.0, 0.0, next_up(half))
    p = np.zeros((Bn, n, N))
    p[:, :, 0] = center
    if order >= 1:
        p[:, np.arange(n), Bs.linear_index] = scale
    # the symbolic remainder: block i = columns [i n, (i+1) n), a ring buffer of Q blocks; two buffers
    # are swapped every step (G_{t+1} = [Phi G_t, diag(r)] is written into the other one)
    G = np.zeros((Bn, n, Q * n))
    G_other = np.zeros((Bn, n, Q * n))
    diag = np.arange(n)
    g = np.zeros((Bn, n))  # upper bound of sum |G| per row (box radius of the symbolic remainder)
    out = np.full((Bn, horizon + 1, n, 2), np.nan)
    out[:, 0] = boxes0
    status = [OK] * Bn
    failed: list[int | None] = [None] * Bn
    alive = np.ones(Bn, dtype=bool)
    tms: list[list[StepTM]] | None = [[] for _ in range(Bn)] if keep_tms else None
    gn = gamma(n + 1)
    gm = gamma(m + 1)
    n_lin = len(lin_idx)

    # controller index per step; a new controller only where K or b changes (constant gains are common)
    kidx = np.minimum(t0 + np.arange(max(horizon, 1)), Hk - 1)
    same = np.zeros(len(kidx), dtype=bool)
    if len(kidx) > 1:
        a_, b_ = kidx[1:], kidx[:-1]
        same[1:] = (a_ == b_) | (np.all(K[:, a_] == K[:, b_], axis=(0, 2, 3)) & np.all(b[:, a_] == b[:, b_], axis=(0, 2)))

    if use_jit:  # all steps' rows, |rows| and offsets at once, each step's slice contiguous for the kernels
        Kst = np.moveaxis(K[:, kidx], 1, 0)  # (steps, B, m, n)
        M_steps = np.ascontiguousarray(Kst if not n_lin else np.concatenate(
            [np.broadcast_to(Am, (len(kidx), Bn, n_lin, n)), Kst], axis=2))
        aM_steps = np.abs(M_steps)
        b_steps = np.ascontiguousarray(np.moveaxis(b[:, kidx], 1, 0))  # (steps, B, m)

    def rows_matrix(t: int) -> np.ndarray:
        """(B, n_lin + m, n): the linear atoms' coefficients over the controller gains of step t."""
        if use_jit:
            return M_steps[t]
        Kt = K[:, kidx[min(t, len(kidx) - 1)]]
        if not n_lin:
            return Kt
        return np.concatenate([np.broadcast_to(Am, (Bn, n_lin, n)), Kt], axis=1)

    def keep(p: np.ndarray, g: np.ndarray) -> None:
        if tms is not None:
            for i in range(Bn):
                tms[i].append(StepTM(p[i].copy(), g[i].copy(), Bs.exponents, center[i], scale[i]))

    def observe_np(t: int, p: np.ndarray, G: np.ndarray, used: int, g: np.ndarray, M: np.ndarray, aM: np.ndarray,
                   box: tuple | None):
        """Range and box of the set p + G e, the linear atoms' bounds and the controller's TM for step t.

        One product ``M p`` gives the linear atoms ``a_m . p`` and ``K_t p``; one ``poly_bounds3`` bounds them
        together with p; one ``M G`` gives the atoms' and the controller's share of the symbolic part."""
        nr = M.shape[1]
        if nr:
            Z = np.matmul(M, p)  # (B, nr, N)
            if N <= 64:  # small arrays: one call on the stacked rows is cheaper
                b3 = Bs.poly_bounds3(np.concatenate([p, Z], axis=1))
                bz = b3[:, n:]
            else:  # large ones: no big temporary
                b3 = Bs.poly_bounds3(p)
                bz = Bs.poly_bounds3(Z)
            # rounding of M p and of M G (dot products of n terms), |M| (sum|p| and g) in one product
            sg = np.empty((Bn, n, 2))
            sg[:, :, 0] = b3[:, :n, 2]
            sg[:, :, 1] = g
            e2 = gn * np.matmul(aM, sg)  # (B, nr, 2)
            if used:
                MG = _sum(np.abs(np.matmul(M, G[:, :, :used])), -1)  # (B, nr)
            else:
                MG = 0.0
        else:
            b3 = Bs.poly_bounds3(p)
        prange = Bs.range_from(p[:, :, 0], b3[:, :n], zero_rad)
        R = Interval._raw(next_down(prange.lo - g), next_up(prange.hi + g))
        lo, hi = (R.lo, R.hi) if box is None else box
        big = ~(np.maximum(-lo, hi).max(axis=1) <= divergence)
        if n_lin:
            tot = bz[:, :n_lin, 1] + e2[:, :n_lin, 0] + e2[:, :n_lin, 1]
            tot = tot + MG[:, :n_lin] if used else tot
            if ar_any:  # inexact atom coefficients: |(a - a_m) s| <= a_r |s|
                tot = tot + np.maximum(np.abs(lo), np.abs(hi)) @ Ar.T
            vals = next_up(next_up(Z[:, :n_lin, 0] + Bs.up(tot)) + c_hi)
        else:
            vals = None
        ctl = None
        if m and t < horizon:
            bt = b[:, kidx[t]]
            vc = Z[:, n_lin:].copy()
            vc[:, :, 0] += bt
            c0 = vc[:, :, 0]
            vrad = Bs.up(e2[:, n_lin:, 0] + U * np.abs(c0))
            bv = bz[:, n_lin:]
            # the controller over the whole set: K (p + G e) + b, |K G e| <= sum |fl(K G)| + gn |K| g
            kg = e2[:, n_lin:, 1] + MG[:, n_lin:] if used else e2[:, n_lin:, 1]
            V = Bs.range_from(c0, bv, vrad + kg)  # contains the range of v = K p + b (vrad alone)
            Ub = Interval._raw(np.minimum(np.maximum(V.lo, low), high), np.minimum(np.maximum(V.hi, low), high))
            inside = (V.lo >= low) & (V.hi <= high)
            all_inside = bool(_all(inside))
            code = None if all_inside else (inside.astype(np.int8) + 2 * ((V.hi <= low) | (V.lo >= high)))
            ctl = (TM(vc, vrad), bv, V, Ub, inside, code, all_inside)
        return R, lo, hi, big, vals, ctl

    def observe_jit(t: int, p: np.ndarray, G: np.ndarray, used: int, g: np.ndarray, M: np.ndarray, aM: np.ndarray,
                    box: tuple | None):
        """``observe_np`` in one compiled kernel (velm.reach.jit.observe)."""
        has_ctl = bool(m and t < horizon)
        bt = b_steps[min(t, len(kidx) - 1)] if m else zero_ur
        box_lo, box_hi = (np.ascontiguousarray(box[0], dtype=float), np.ascontiguousarray(box[1], dtype=float)) \
            if box is not None else (zero_rad, zero_rad)
        Rlo, Rhi, lo, hi, big, vals, vc, vrad, Vlo, Vhi, bv, Ulo, Uhi, inside, code, all_inside = jit.observe(
            p, G, used, g, M, aM, n_lin, gn, Ar_j, ar_any, c_hi_j, bt, has_ctl, box_lo, box_hi, box is not None,
            low_c, high_c, float(divergence), tabs[4], tabs[8], tabs[9])
        ctl = None
        if has_ctl:
            ctl = (TM(vc, vrad), bv, Interval._raw(Vlo, Vhi), Interval._raw(Ulo, Uhi), inside,
                   None if all_inside else code, all_inside)
        return Interval._raw(Rlo, Rhi), lo, hi, big, (vals if n_lin else None), ctl

    def observe(t: int, p: np.ndarray, G: np.ndarray, used: int, g: np.ndarray, M: np.ndarray, aM: np.ndarray,
                box: tuple | None):
        """The box R of the set p + G e (lo, hi: ``box`` where given), the divergence mask, the atom bounds of
        step t (into ``atom_upper``) and the controller's TM for step t with its saturation pattern."""
        R, lo, hi, big, vals, ctl = (observe_jit if use_jit else observe_np)(t, p, G, used, g, M, aM, box)
        if atoms:
            if poly_idx:
                allv = np.full((Bn, len(atoms)), np.inf)
                if n_lin:
                    allv[:, lin_idx] = vals
                for j, prog in zip(poly_idx, poly_progs):
                    ins = [TM(p[:, i], g[:, i]) for i in range(n)]
                    (res,), _ = run_tm(prog, Bs, ins, (Bn,))
                    allv[:, j] = Bs.range(res).hi
                vals = allv
            if not _all(alive):
                vals = np.where(alive[:, None], vals, np.inf)
            atom_upper[:, t] = vals
        return R, lo, hi, big, ctl

    Jlo = np.broadcast_to(cm.const_jac_lo, (Bn, n, n + m)).copy()  # dynamic entries overwritten each step
    Jhi = np.broadcast_to(cm.const_jac_hi, (Bn, n, n + m)).copy()
    zero_rad = np.zeros((Bn, n))
    zero_u, zero_ur = np.zeros((Bn, 0, N)), np.zeros((Bn, 0))
    zero_code = np.zeros((Bn, m), dtype=np.int8)
    low_c, high_c = np.ascontiguousarray(low, dtype=float), np.ascontiguousarray(high, dtype=float)
    clip_lo_c = np.ascontiguousarray(clip_lo, dtype=float) if state_clip is not None else zero_rad[0]
    clip_hi_c = np.ascontiguousarray(clip_hi, dtype=float) if state_clip is not None else zero_rad[0]
    jac_region = None
    n_jac = 0
    jac_version = 0
    phi_key = phi_code = None
    R_prev = U_prev = None
    M = rows_matrix(0)
    aM = aM_steps[0] if use_jit else np.abs(M)
    R, _, _, _, ctl = observe(0, p, G, 0, g, M, aM, (boxes0[..., 0], boxes0[..., 1]))
    keep(p, g)

    for t in range(horizon):
        kt = kidx[t]
        Kt = K[:, kt]
        # -------- controller on the polynomial part: v = K p + b, u = clip(v)
        if m:
            v, bv, V, Ub, inside, code, all_inside = ctl
            if all_inside:  # then also the range of v is inside
                u = v
            else:
                u = Bs.clip(v, low, high, rng=Bs.range_from(v.coef[:, :, 0], bv, v.rad))
        # -------- f on the polynomial part, then the cutoff (with ``rescale`` Flow*'s x = c0 + S r: the
        # cutoff applies to the coefficients of r = (x - c0) / S)
        if use_jit:
            uc, ur = (np.ascontiguousarray(u.coef), np.ascontiguousarray(u.rad)) if m else (zero_u, zero_ur)
            qc, qr, bad, qlo, qhi = jit.run_program(*enc, p, zero_rad, uc, ur, *tabs, float(cutoff), bool(rescale))
        else:
            if m:
                ic = np.concatenate([p, u.coef], axis=1)
                ir = np.concatenate([zero_rad, u.rad], axis=1)
            else:
                ic, ir = p, zero_rad
            qc, qr, bad = run_tm_stacked(cm.f, Bs, ic, ir)
            if rescale:
                bq = Bs.poly_bounds3(qc)
                thr = cutoff * np.maximum(bq[..., 0], bq[..., 1])
                qtm = Bs.sweep(TM(qc, qr), thr[..., None])
            else:
                qtm = Bs.sweep(TM(qc, qr), cutoff)
            qc, qr = qtm.coef, qtm.rad
        # -------- slopes over the whole step set
        if not m:
            Ub, all_inside, code = Interval._raw(np.zeros((Bn, 0)), np.zeros((Bn, 0))), True, None
        if cm.jac is not None:
            # interval Jacobians over a padded region, reused while the step sets stay inside it
            if jac_region is None or not _inside(R, Ub, jac_region, m):
                sR = sU = None
                if jac_lookahead > 0 and R_prev is not None:  # stretch along the last step's moves
                    sR = _stretch(R, R_prev, jac_lookahead, JAC_STRETCH_MAX)
                    if m:
                        sU = _stretch(Ub, U_prev, jac_lookahead, JAC_STRETCH_MAX)
                jac_region, jbad = _eval_jacobian(cm, R, Ub, low, high, Jlo, Jhi, jac_pad, sR, sU, use_jit)
                bad = bad | jbad
                jac_version += 1
                n_jac += 1
            R_prev, U_prev = R, Ub
        key = (jac_version, kt if t == 0 or not same[t] else phi_key[1], all_inside)
        refresh = phi_key is None or key != phi_key or (code is not None and not np.array_equal(code, phi_code))
        if refresh and use_jit:
            Phi, JrP, phi_bad = jit.phi_update(Jlo, Jhi, np.ascontiguousarray(Kt), zero_code if code is None else code,
                                               all_inside, n, gm, gn, tabs[8], tabs[9])
        elif refresh:
            Jm_all = Jlo * 0.5 + Jhi * 0.5
            Jr_all = np.nextafter(np.maximum(Jhi - Jm_all, Jm_all - Jlo), np.inf)
            Jxm, Jxr = Jm_all[:, :, :n], Jr_all[:, :, :n]
            if m:
                Jum, Jur = Jm_all[:, :, n:], Jr_all[:, :, n:]
                aK = np.abs(Kt)
                if all_inside:  # Lambda = I exactly
                    Cm = Jum @ Kt
                    Cr = Jur @ aK + gm * (np.abs(Jum) @ aK)
                else:
                    lam_m = np.where(inside, 1.0, np.where(code == 2, 0.0, 0.5))
                    lam_r = np.where(code > 0, 0.0, 0.5)
                    LKm = lam_m[:, :, None] * Kt  # exact: lam in {0, 0.5, 1}
                    LKr = lam_r[:, :, None] * aK
                    Cm = Jum @ LKm
                    aJum, aLKm = np.abs(Jum), np.abs(LKm)
                    Cr = aJum @ LKr + Jur @ aLKm + Jur @ LKr + gm * (aJum @ aLKm)
                Phi = Jxm + Cm
                Jr = Bs.up(Jxr + Cr + U * np.abs(Phi))
            else:
                Phi, Jr = Jxm, Jxr
            # r gets Jr g (the slopes' radius) and gn |Phi| g (rounding of Phi G): one matrix
            JrP = Bs.up(Jr + gn * np.abs(Phi))
            phi_bad = ~np.isfinite(_sum(Phi.reshape(Bn, -1), 1) + _sum(JrP.reshape(Bn, -1), 1))
        if refresh:
            phi_key, phi_code = key, code
        # -------- symbolic remainder update
        w = t % Q
        used = min(t + 1, Q) * n
        ws = slice(w * n, (w + 1) * n)
        Gn = G_other
        if use_jit:
            gnew, leave = jit.remainder_update(Phi, JrP, G, Gn, t, Q, qr, g, eps_vec, qlo, qhi, clip_lo_c, clip_hi_c,
                                               state_clip is not None, tabs[8], tabs[9])
        else:
            if t:
                prev = min(t, Q) * n
                np.matmul(Phi, G[:, :, :prev], out=Gn[:, :, :prev])
            rnew = qr + _matvec_up(JrP, g, Bs) + eps
            if t >= Q:  # the oldest block is boxed into the new one
                rnew = rnew + _sum(np.abs(Gn[:, :, ws]), -1)
            rnew = Bs.up(rnew)
            Gn[:, :, ws] = 0.0
            Gn[:, diag, w * n + diag] = rnew
            gnew = Bs.up(_sum(np.abs(Gn[:, :, :used]), -1))
        # -------- state clip
        if state_clip is not None:
            if not use_jit:
                qrange = Bs.range(TM(qc, np.zeros((Bn, n))))
                leave = np.any((next_down(qrange.lo - gnew) < clip_lo) | (next_up(qrange.hi + gnew) > clip_hi),
                               axis=1)
            if _any(leave):
                ct = Bs.clip(TM(qc, gnew), clip_lo, clip_hi)
                qc = np.where(leave[:, None, None], ct.coef, qc)
                li = np.nonzero(leave)[0]
                Gn[li] = 0.0
                Gn[li[:, None], diag[None, :], w * n + diag[None, :]] = ct.rad[li]
                gnew = np.where(leave[:, None], Bs.up(ct.rad), gnew)
        G_other = G
        p, G, g = qc, Gn, gnew
        # -------- box, atoms, next controller; status
        if t + 1 < horizon and not same[t + 1]:
            M = rows_matrix(t + 1)
            aM = aM_steps[t + 1] if use_jit else np.abs(M)
        # big: NaN, inf or beyond ``divergence`` (lo <= hi, so max(|lo|, |hi|) = max(-lo, hi))
        R, lo, hi, big, ctl = observe(t + 1, p, G, used, g, M, aM, None)
        newly = alive & (bad | big | phi_bad)
        if _any(newly):
            for i in np.nonzero(newly)[0]:
                status[i] = DENOM if bad[i] else DIVERGED
                failed[i] = t + 1
                log.debug("reach: element %d %s at step %d", i, status[i], t + 1)
            alive &= ~newly
            dead = ~alive
            p = np.where(dead[:, None, None], 0.0, p)
            G[dead] = 0.0
            g = np.where(dead[:, None], 0.0, g)
            lo = np.where(dead[:, None], -np.inf, lo)
            hi = np.where(dead[:, None], np.inf, hi)
            R, _, _, _, ctl = observe(t + 1, p, G, used, g, M, aM, (lo, hi))
        out[:, t + 1, :, 0] = lo
        out[:, t + 1, :, 1] = hi
        keep(p, g)
        if not _any(alive):
            out[:, t + 2:, :, 0] = -np.inf
            out[:, t + 2:, :, 1] = np.inf
            break

    loss = step_loss = None
    if atoms:
        step_loss = np.asarray(spec.combine(atom_upper), dtype=float)
        if horizon >= 1:
            loss = np.max(step_loss[:, 1:], axis=1)
        else:
            loss = np.zeros(Bn)
        loss = np.where(np.array([s == OK for s in status]), loss, np.inf)
    log.debug("reach: %d Jacobian evaluations over %d steps", n_jac, horizon)
    return BatchReachResult(
        boxes=out, status=status, failed_step=failed, seconds=time.perf_counter() - start,
        loss=loss, step_loss=step_loss, atom_upper=atom_upper, tms=tms,
    )


def reach(
    model: Any,
    controller: Any,
    init_box: Any,
    horizon: int,
    *,
    spec: Any = None,
    order: int = 4,
    cutoff: float = 1e-10,
    remainder_queue: int = 100,
    state_clip: tuple[Any, Any] | None = None,
    keep_tms: bool = False,
    t0: int = 0,
    split: int | None = None,
    divergence: float = 1e8,
    jac_lookahead: float | None = None,
    rescale: bool = True,
) -> ReachResult:
    """Reachable-set enclosure of one closed loop (see :func:`reach_batch`).

    With ``split`` (parts per dimension) and a ``spec``: when the loss on the whole box is not 0 (the check
    is inconclusive) or the enclosure diverged, the initial box is split into ``split**n`` sub-boxes that run
    as one batch; boxes are then the hulls, atom bounds the maxima over the sub-boxes.
    """
    start = time.perf_counter()
    opts = dict(spec=spec, order=order, cutoff=cutoff, remainder_queue=remainder_queue, state_clip=state_clip,
                t0=t0, divergence=divergence, jac_lookahead=jac_lookahead, rescale=rescale)
    K = np.asarray(controller.K)[None]
    b = np.asarray(controller.b)[None]
    res = reach_batch(model, K, b, controller.low, controller.high, init_box, horizon, keep_tms=keep_tms, **opts)
    one = res.item(0)
    inconclusive = spec is not None and ((one.status == OK and one.loss > 0) or one.status == DIVERGED)
    if split is not None and split > 1 and inconclusive:
        parts = split_box(init_box, split)
        sub = reach_batch(model, K, b, controller.low, controller.high, parts, horizon, **opts)
        one = _merge(sub, spec)
        one.parts = len(parts)
    one.seconds = time.perf_counter() - start
    return one


def _merge(sub: BatchReachResult, spec: Any) -> ReachResult:
    boxes = np.stack([sub.boxes[:, :, :, 0].min(axis=0), sub.boxes[:, :, :, 1].max(axis=0)], axis=-1)
    bad = [s for s in sub.status if s != OK]
    steps = [f for f in sub.failed_step if f is not None]
    atom_upper = sub.atom_upper.max(axis=0)
    step_loss = np.asarray(spec.combine(atom_upper), dtype=float)
    loss = float(np.max(step_loss[1:])) if len(step_loss) > 1 else 0.0
    status = bad[0] if bad else OK
    if bad:
        loss = np.inf
    return ReachResult(boxes=boxes, status=status, failed_step=min(steps) if steps else None,
                       seconds=sub.seconds, atom_upper=atom_upper, step_loss=step_loss, loss=loss)
