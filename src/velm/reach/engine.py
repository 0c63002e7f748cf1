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
from velm.reach.program import Program, compile_program, run_interval, run_tm, run_tm_stacked
from velm.reach.tm import TM, U, Basis, basis, gamma

__all__ = ["ReachResult", "BatchReachResult", "StepTM", "CompiledModel", "compile_model", "reach", "reach_batch"]

log = logging.getLogger(__name__)
_sum = np.add.reduce

OK = "ok"
DIVERGED = "diverged"
DENOM = "denominator may vanish"


# ----------------------------------------------------------------------------------------- results
@dataclass
class StepTM:
    """The set at one step: ``{ coef(z) + [-rad, rad] }`` over z in [-1,1]^n, with x0 = center + scale * z."""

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
def _compile_cached(exprs: tuple, symbols: tuple, n: int) -> CompiledModel:
    m = len(symbols) - n
    f = compile_program(list(exprs), list(symbols), linear_head=True)
    entries, jexprs = [], []
    clo = np.zeros((n, n + m))
    chi = np.zeros((n, n + m))
    for i, e in enumerate(exprs):
        for j, s in enumerate(symbols):
            d = sympy.diff(e, s)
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
    """Compile a SymbolicModel's expressions and their Jacobian once (cached on the expressions)."""
    syms = tuple(model.symbols)
    return _compile_cached(tuple(model.exprs), syms, model.n_state)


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
    ok = bool(np.all(R.lo >= region[0]) and np.all(R.hi <= region[1]))
    if ok and m:
        ok = bool(np.all(Ub.lo >= region[2]) and np.all(Ub.hi <= region[3]))
    return ok


def _eval_jacobian(cm: "CompiledModel", R: Interval, Ub: Interval, low, high, Jlo, Jhi, pad: float):
    """Fill the dynamic entries of Jlo/Jhi with interval derivatives over R x Ub padded by ``pad`` times its
    width (the padding lets later steps reuse it). Falls back to the unpadded region when the padded one
    would contain a vanishing denominator. Returns the region used and the may-vanish mask."""
    def padded(iv: Interval, lo_b=None, hi_b=None) -> Interval:
        w = iv.hi - iv.lo
        extra = pad * w + pad * 1e-3 * (1.0 + np.abs(iv.lo) + np.abs(iv.hi))
        lo, hi = next_down(iv.lo - extra), next_up(iv.hi + extra)
        if lo_b is not None:
            lo, hi = np.maximum(lo, lo_b), np.minimum(hi, hi_b)
        return Interval._raw(lo, hi)

    n, m = cm.n, cm.m
    for attempt in (0, 1):
        Rp = padded(R) if attempt == 0 and pad > 0 else R
        Up = padded(Ub, low, high) if attempt == 0 and pad > 0 and m else Ub
        ins = [Rp[:, i] for i in range(n)] + [Up[:, j] for j in range(m)]
        jvals, jbad = run_interval(cm.jac, ins)
        if jbad.any() and attempt == 0 and pad > 0:
            continue
        for (i, j), iv in zip(cm.jac_entries, jvals):
            Jlo[:, i, j] = iv.lo
            Jhi[:, i, j] = iv.hi
        return (Rp.lo, Rp.hi, Up.lo, Up.hi), jbad
    raise AssertionError("unreachable")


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
) -> BatchReachResult:
    """Reachable-set enclosures for B controllers and/or B initial boxes in one vectorised computation.

    K: (B, H, m, n), b: (B, H, m); step t uses index min(t0 + t, H - 1). init_boxes: (n, 2) shared or
    (B, n, 2). Returns boxes (B, horizon + 1, n, 2); with ``spec`` also sound per-step atom upper bounds
    computed on the Taylor models, the per-step loss and the loss over steps 1..horizon.
    """
    with np.errstate(all="ignore"):
        return _reach_batch(model, K, b, low, high, init_boxes, horizon, spec=spec, order=order, cutoff=cutoff,
                            remainder_queue=remainder_queue, state_clip=state_clip, keep_tms=keep_tms, t0=t0,
                            divergence=divergence, jac_pad=jac_pad)


def _reach_batch(model, K, b, low, high, init_boxes, horizon, *, spec, order, cutoff, remainder_queue, state_clip,
                 keep_tms, t0, divergence, jac_pad) -> BatchReachResult:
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
        aAm_T = np.abs(Am).T
    poly_progs = [_compile_atom(atoms[i].expr, sym_state) for i in poly_idx]
    atom_upper = np.full((Bn, horizon + 1, len(atoms)), np.inf) if atoms else None

    # ---- initial state: x = c + r z
    center = boxes0[..., 0] * 0.5 + boxes0[..., 1] * 0.5
    scale = next_up(np.maximum(boxes0[..., 1] - center, center - boxes0[..., 0]))
    p = np.zeros((Bn, n, N))
    p[:, :, 0] = center
    if order >= 1:
        p[:, np.arange(n), Bs.linear_index] = scale
    G = np.zeros((Bn, n, Q * n))  # block i = columns [i n, (i+1) n), a ring buffer of Q blocks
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

    def record_atoms(t: int, p: np.ndarray, G: np.ndarray, used: int, g: np.ndarray, box_lo, box_hi) -> None:
        if not atoms:
            return
        vals = np.full((Bn, len(atoms)), np.inf)
        if lin_idx:
            lc = np.matmul(Am, p)
            err = gn * (_sum(np.abs(p), -1) @ aAm_T)
            down, upb = Bs.poly_bounds(lc)
            AG = np.matmul(Am, G[:, :, :used])  # (B, a, used)
            sg = _sum(np.abs(AG), -1) + gn * (g @ aAm_T)
            tot = upb + err + sg
            if ar_any:  # inexact atom coefficients: |(a - a_m) s| <= a_r |s|
                tot = tot + np.maximum(np.abs(box_lo), np.abs(box_hi)) @ Ar.T
            hi = next_up(lc[..., 0] + Bs.up(tot))
            hi = next_up(hi + c_hi)
            vals[:, lin_idx] = hi
        for j, prog in zip(poly_idx, poly_progs):
            ins = [TM(p[:, i], g[:, i]) for i in range(n)]
            (res,), _ = run_tm(prog, Bs, ins, (Bn,))
            vals[:, j] = Bs.range(res).hi
        vals[~alive] = np.inf
        atom_upper[:, t] = vals

    def keep(p: np.ndarray, g: np.ndarray) -> None:
        if tms is not None:
            for i in range(Bn):
                tms[i].append(StepTM(p[i].copy(), g[i].copy(), Bs.exponents, center[i], scale[i]))

    Jlo = np.broadcast_to(cm.const_jac_lo, (Bn, n, n + m)).copy()  # dynamic entries overwritten each step
    Jhi = np.broadcast_to(cm.const_jac_hi, (Bn, n, n + m)).copy()
    zero_rad = np.zeros((Bn, n))
    jac_region = None
    n_jac = 0
    prange = Bs.range(TM(p, zero_rad))
    record_atoms(0, p, G, 0, g, boxes0[..., 0], boxes0[..., 1])
    keep(p, g)

    for t in range(horizon):
        kt = min(t0 + t, Hk - 1)
        Kt = K[:, kt]
        bt = b[:, kt]
        # -------- controller on the polynomial part: v = K p + b, u = clip(v)
        vc = Kt @ p
        vc[:, :, 0] += bt
        verr = gn * (np.abs(Kt) @ _sum(np.abs(p), -1)[..., None])[..., 0] + U * np.abs(vc[:, :, 0])
        v = TM(vc, Bs.up(verr))
        vrange = Bs.range(v)
        u = Bs.clip(v, low, high, rng=vrange)
        # -------- f on the polynomial part
        if m:
            ic = np.concatenate([p, u.coef], axis=1)
            ir = np.concatenate([zero_rad, u.rad], axis=1)
        else:
            ic, ir = p, zero_rad
        qc, qr, bad = run_tm_stacked(cm.f, Bs, ic, ir)
        qtm = Bs.sweep(TM(qc, qr), cutoff)
        qc, qr = qtm.coef, qtm.rad
        # -------- slopes over the whole step set
        R = Interval._raw(next_down(prange.lo - g), next_up(prange.hi + g))
        kg = _matvec_up(np.abs(Kt), g, Bs)
        V = Interval._raw(next_down(vrange.lo - kg), next_up(vrange.hi + kg))
        Ub = V.clip(low, high)
        inside = (V.lo >= low) & (V.hi <= high)
        flat = (V.hi <= low) | (V.lo >= high)
        lam_m = np.where(inside, 1.0, np.where(flat, 0.0, 0.5))
        lam_r = np.where(inside | flat, 0.0, 0.5)
        if cm.jac is not None:
            # interval Jacobians over a padded region, reused while the step sets stay inside it
            if jac_region is None or not _inside(R, Ub, jac_region, m):
                jac_region, jbad = _eval_jacobian(cm, R, Ub, low, high, Jlo, Jhi, jac_pad)
                bad = bad | jbad
                Jm_all = Jlo * 0.5 + Jhi * 0.5
                Jr_all = np.nextafter(np.maximum(Jhi - Jm_all, Jm_all - Jlo), np.inf)
                n_jac += 1
        elif t == 0:
            Jm_all = Jlo * 0.5 + Jhi * 0.5
            Jr_all = np.nextafter(np.maximum(Jhi - Jm_all, Jm_all - Jlo), np.inf)
        Jxm, Jxr = Jm_all[:, :, :n], Jr_all[:, :, :n]
        if m:
            Jum, Jur = Jm_all[:, :, n:], Jr_all[:, :, n:]
            LKm = lam_m[:, :, None] * Kt  # exact: lam in {0, 0.5, 1}
            LKr = lam_r[:, :, None] * np.abs(Kt)
            Cm = Jum @ LKm
            aJum, aLKm = np.abs(Jum), np.abs(LKm)
            Cr = aJum @ LKr + Jur @ aLKm + Jur @ LKr + gm * (aJum @ aLKm)
            Phi = Jxm + Cm
            Jr = Bs.up(Jxr + Cr + U * np.abs(Phi))
        else:
            Phi, Jr = Jxm, Jxr
        # -------- symbolic remainder update
        w = t % Q
        used = min(t + 1, Q) * n
        ws = slice(w * n, (w + 1) * n)
        Gn = np.zeros_like(G) if t + 1 < Q else np.empty_like(G)
        if t:
            prev = min(t, Q) * n
            np.matmul(Phi, G[:, :, :prev], out=Gn[:, :, :prev])
        rnew = qr + _matvec_up(Jr, g, Bs) + eps + gn * _matvec_up(np.abs(Phi), g, Bs)
        if t >= Q:  # the oldest block is boxed into the new one
            rnew = rnew + _sum(np.abs(Gn[:, :, ws]), -1)
        rnew = Bs.up(rnew)
        Gn[:, :, ws] = 0.0
        Gn[:, diag, w * n + diag] = rnew
        gnew = Bs.up(_sum(np.abs(Gn[:, :, :used]), -1))
        # -------- state clip
        if state_clip is not None:
            qrange = Bs.range(TM(qc, np.zeros((Bn, n))))
            leave = np.any((next_down(qrange.lo - gnew) < clip_lo) | (next_up(qrange.hi + gnew) > clip_hi), axis=1)
            if leave.any():
                ct = Bs.clip(TM(qc, gnew), clip_lo, clip_hi)
                qc = np.where(leave[:, None, None], ct.coef, qc)
                Gc = np.zeros_like(Gn)
                Gc[:, diag, w * n + diag] = ct.rad
                Gn = np.where(leave[:, None, None], Gc, Gn)
                gnew = np.where(leave[:, None], Bs.up(ct.rad), gnew)
        p, G, g = qc, Gn, gnew
        # -------- box, status
        prange = Bs.range(TM(p, zero_rad))
        lo = next_down(prange.lo - g)
        hi = next_up(prange.hi + g)
        # one sum per array: any inf or NaN entry makes the element's total non-finite
        chk = _sum(hi - lo, 1) + _sum(g, 1) + _sum(Phi.reshape(Bn, -1), 1) + _sum(Jr.reshape(Bn, -1), 1)
        fin = np.isfinite(chk)
        big = np.maximum(np.abs(lo), np.abs(hi)).max(axis=1) > divergence
        newly = alive & (bad | ~fin | big)
        for i in np.nonzero(newly)[0]:
            status[i] = DENOM if bad[i] else DIVERGED
            failed[i] = t + 1
            log.debug("reach: element %d %s at step %d", i, status[i], t + 1)
        alive &= ~newly
        if not alive.all():
            dead = ~alive
            p = np.where(dead[:, None, None], 0.0, p)
            G = np.where(dead[:, None, None], 0.0, G)
            g = np.where(dead[:, None], 0.0, g)
            prange = Interval(np.where(dead[:, None], 0.0, prange.lo), np.where(dead[:, None], 0.0, prange.hi))
            lo = np.where(dead[:, None], -np.inf, lo)
            hi = np.where(dead[:, None], np.inf, hi)
        out[:, t + 1, :, 0] = lo
        out[:, t + 1, :, 1] = hi
        record_atoms(t + 1, p, G, used, g, lo, hi)
        keep(p, g)
        if not alive.any():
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
) -> ReachResult:
    """Reachable-set enclosure of one closed loop (see :func:`reach_batch`).

    With ``split`` (parts per dimension) and a ``spec``: when the loss on the whole box is not 0 (the check
    is inconclusive) or the enclosure diverged, the initial box is split into ``split**n`` sub-boxes that run
    as one batch; boxes are then the hulls, atom bounds the maxima over the sub-boxes.
    """
    start = time.perf_counter()
    opts = dict(spec=spec, order=order, cutoff=cutoff, remainder_queue=remainder_queue, state_clip=state_clip,
                t0=t0, divergence=divergence)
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
