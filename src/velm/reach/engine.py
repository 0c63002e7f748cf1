"""Closed-loop reachability: s_{t+1} in f(s_t, clip(K_t s_t + b_t, low, high)) + [-eps, eps].

The set at step t is a :class:`SymbolicSet` ``X_t = { p_t(z) + G_t e : z in [-1,1]^n, e in [-1,1]^(Q n) }``:

* ``p_t`` is a vector polynomial (order k) over the normalised initial-set variables z (the initial box is
  ``c + r z``), computed by running the compiled TM program of f on ``p_{t-1}``;
* ``G_t e`` is the symbolic remainder (Flow*/POLAR): a queue of at most Q boxes, each carried through the
  point matrices Phi of the later steps instead of being re-boxed. Per step,

      f(p + d, sat(K(p + d) + b)) - f(p, sat(Kp + b)) = A d,  A in Jx + Ju Lambda K  (mean value theorem)

  with Jx, Ju interval Jacobians of f over the whole step set and Lambda in [0, 1] the slope of the
  saturation. With Phi = mid(A): A d in Phi d + rad(A)|d|, so G_{t+1} = [Phi G_t, diag(r)] where r collects
  the TM remainder of f(p), rad(A) |G_t| 1, eps and the rounding error of the product Phi G_t.

One step of :class:`_Engine` is the sequence of its methods, each the code of one part of docs/soundness.md §6:
``observe`` (the box, the atoms, the controller), ``saturate`` (the controller's clip), ``image`` (f on the
polynomial part and the cutoff), ``update_jacobian`` and ``update_slopes`` (Jacobian reuse, Phi), ``advance``
(the remainder queue), ``clip_states`` (the state clip) and ``record_failures`` (divergence and vanishing
denominators). Every bound is computed by a kernel of :mod:`velm.reach.jit`; every decision is made per
batch element, so an element's result does not depend on the rest of its batch.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from typing import Any, Sequence

import numpy as np
import sympy

from velm.errors import ReachError
from velm.interval import Interval, eval_sympy
from velm.reach import jit
from velm.reach.compiled import CompiledModel, compile_model
from velm.reach.inputs import BatchInputs, check_inputs
from velm.reach.options import ReachOptions, Status
from velm.reach.program import Program, compile_program
from velm.reach.tm import Basis, basis
from velm.rounding import gamma, next_down, next_up

__all__ = ["ReachResult", "BatchReachResult", "StepTM", "SymbolicSet", "CompiledModel", "compile_model", "reach",
           "reach_batch", "split_box", "queue_upf", "JAC_STRETCH_MAX"]

log = logging.getLogger(__name__)

#: the Jacobian lookahead stretches each side of the region by at most this fraction of its width, which
#: bounds what it can cost in tightness (sets that move fast relative to their size re-evaluate instead)
JAC_STRETCH_MAX = 0.25
#: the Jacobian region's padding has an absolute part of ``jac_pad`` times this times (1 + |lo| + |hi|)
JAC_PAD_ABS = 1e-3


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
    """One closed loop: boxes (horizon + 1, n, 2), the status (``Status.OK`` only when every bound behind the
    boxes and atom bounds was computed) and the first failed step; with a spec the atoms' upper bounds
    (horizon + 1, n_atoms), the per-step loss and the loss over steps 1..horizon."""

    boxes: np.ndarray
    status: Status
    failed_step: int | None
    seconds: float
    atom_upper: np.ndarray | None = None
    step_loss: np.ndarray | None = None
    loss: float | None = None
    tms: list[StepTM] | None = None
    parts: int = 1

    @property
    def ok(self) -> bool:
        return self.status == Status.OK


@dataclass
class BatchReachResult:
    """B closed loops: boxes (B, horizon + 1, n, 2) and per element what :class:`ReachResult` holds."""

    boxes: np.ndarray
    status: list[Status]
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


# ----------------------------------------------------------------------------------------- the set
@dataclass(slots=True)
class SymbolicSet:
    """The sets ``{ p(z) + G e : z in [-1, 1]^n, e in [-1, 1]^(Q n) }`` of a batch (soundness.md §6).

    ``p`` (B, n, N): the polynomial part (no remainder of its own); ``G`` (B, n, Q n): the symbolic-remainder
    queue, a ring buffer of Q blocks of n columns of which the first ``used`` columns are filled; ``g`` (B, n):
    an upper bound of sum_cols |G| per row (the box radius of the symbolic part)."""

    p: np.ndarray
    G: np.ndarray
    g: np.ndarray
    used: int = 0


@dataclass(slots=True)
class ControllerTM:
    """The controller v = K_t x + b_t of one step over the set: the TM (``coef``, ``rad``) of K_t p + b_t, the
    range [Vlo, Vhi] of v over the whole set (symbolic part included), its clip [Ulo, Uhi] to the action
    bounds, and the saturation pattern ``code`` (1: inside the bounds, 2: saturated on one side, 0: partly)."""

    coef: np.ndarray
    rad: np.ndarray
    Vlo: np.ndarray
    Vhi: np.ndarray
    Ulo: np.ndarray
    Uhi: np.ndarray
    code: np.ndarray
    all_inside: bool


@dataclass(slots=True)
class Observation:
    """What a step's set gives: its box [Rlo, Rhi], the reported box [lo, hi] (the initial box at step 0),
    ``big`` where it is not finite or beyond ``divergence``, and the controller of the step (None without
    actions or after the last step)."""

    Rlo: np.ndarray
    Rhi: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    big: np.ndarray
    controller: ControllerTM | None


@dataclass
class JacobianRegions:
    """Interval Jacobians (B, n, n + m) and, per element, the box over states and actions they bound."""

    Jlo: np.ndarray
    Jhi: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    valid: np.ndarray
    evaluations: int = 0


@dataclass(slots=True)
class Slopes:
    """Phi (B, n, n), JrP >= rad(A) + gamma_{n+1} |Phi| (B, n, n) and where either is not finite, with what they
    were computed from (the Jacobians' evaluation count, the gain index, the saturation pattern)."""

    Phi: np.ndarray
    JrP: np.ndarray
    bad: np.ndarray
    key: tuple
    code: np.ndarray
    all_inside: bool


# ----------------------------------------------------------------------------------------- helpers
def queue_upf(Bs: Basis, queue: int, n: int) -> float:
    """The rounding factor of the sums over the remainder queue: ``sum |G|`` (the new g) and ``sum |M G|``
    (the atoms' and the controller's share) run over up to ``queue * n`` columns, plus the few terms added to
    them before one ``up`` (n atom-coefficient terms, the polynomial bound, two dot-product roundings)."""
    return Bs.upf_for(queue * n + n + 8)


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


@lru_cache(maxsize=64)
def _compile_atom(expr: sympy.Expr, symbols: tuple) -> Program:
    return compile_program([expr], list(symbols), linear_head=True)


def _exact_interval(x: Any) -> Interval:
    if isinstance(x, sympy.Basic):
        return eval_sympy(x, {})
    if isinstance(x, (int, Fraction)):
        return Interval.from_number(x)
    return Interval.from_number(float(x))


@lru_cache(maxsize=256)
def _linear_atom_tables(atoms: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoints, radii and constant upper bounds enclosing the exact coefficients of linear atoms."""
    A_iv = [[_exact_interval(c) for c in coeffs] for coeffs, _ in atoms]
    Am = np.array([[float(c.mid) for c in row] for row in A_iv])
    Ar = np.array([[float(c.rad) if c.hi != c.lo else 0.0 for c in row] for row in A_iv])
    c_hi = np.array([float(_exact_interval(const).hi) for _, const in atoms])
    return Am, Ar, c_hi


def _padded(lo: np.ndarray, hi: np.ndarray, pad: float, shift: tuple | None, bound_lo=None, bound_hi=None):
    """The box [lo, hi] padded by ``pad`` of its width (plus a small absolute part) and stretched by ``shift``
    = (lo, hi) moves, intersected with the bounds; any box containing [lo, hi] is a valid region, and [lo, hi]
    itself is kept where the arithmetic went wrong."""
    extra = pad * (hi - lo) + pad * JAC_PAD_ABS * (1.0 + np.abs(lo) + np.abs(hi))
    plo, phi = lo - extra, hi + extra
    if shift is not None:
        plo = np.minimum(plo, plo + shift[0])
        phi = np.maximum(phi, phi + shift[1])
    plo, phi = next_down(plo), next_up(phi)
    if bound_lo is not None:
        plo, phi = np.maximum(plo, bound_lo), np.minimum(phi, bound_hi)
    return np.where(plo <= lo, plo, lo), np.where(phi >= hi, phi, hi)


def _stretch(lo, hi, prev_lo, prev_hi, steps: float, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) shifts: ``steps`` times the last move of each endpoint, each at most ``cap`` times the width."""
    lim = cap * (hi - lo)
    return np.maximum(steps * (lo - prev_lo), -lim), np.minimum(steps * (hi - prev_hi), lim)


# ----------------------------------------------------------------------------------------- the engine
class _Engine:
    """The state and the per-step work of one ``reach_batch`` call (see the module docstring)."""

    def __init__(self, cm: CompiledModel, inp: BatchInputs, options: ReachOptions, spec: Any, state_names,
                 symbols, keep_tms: bool):
        self.cm, self.inp, self.opt = cm, inp, options
        n, m = cm.n, cm.m
        self.n, self.m, self.B, self.H = n, m, inp.size, inp.horizon
        self.Q = options.remainder_queue
        self.Bs: Basis = basis(n, options.order)
        Bs = self.Bs
        self.N = Bs.N
        self.tabs = Bs.tables()
        self.upf, self.eta = Bs.upf, Bs.eta
        self.upf_q = queue_upf(Bs, self.Q, n)
        self.gn, self.gm = gamma(n + 1), gamma(m + 1)
        self.enc = jit.encode_program(cm.f)
        self.jac_enc = jit.encode_program(cm.jac) if cm.jac is not None else None
        self.lookahead = options.jac_lookahead
        if self.lookahead is None:  # stretch only Jacobians that are costly to evaluate (intrinsics, divisions)
            self.lookahead = 4.0 if cm.costly_jacobian else 0.0
        self._prepare_spec(spec, state_names, symbols)
        self._prepare_controllers()
        B, N = self.B, self.N
        self.zero_rad = np.zeros((B, n))
        self.zero_u, self.zero_ur = np.zeros((B, 0, N)), np.zeros((B, 0))
        self.has_clip = inp.clip_lo is not None
        self.clip_lo = inp.clip_lo if self.has_clip else np.zeros(n)
        self.clip_hi = inp.clip_hi if self.has_clip else np.zeros(n)
        self.status = [Status.OK] * B
        self.failed: list[int | None] = [None] * B
        self.alive = np.ones(B, dtype=bool)
        self.boxes = np.full((B, self.H + 1, n, 2), np.nan)
        self.boxes[:, 0] = inp.boxes
        self.tms: list[list[StepTM]] | None = [[] for _ in range(B)] if keep_tms else None
        self.jac = JacobianRegions(np.broadcast_to(cm.const_jac_lo, (B, n, n + m)).copy(),
                                   np.broadcast_to(cm.const_jac_hi, (B, n, n + m)).copy(),
                                   np.zeros((B, n + m)), np.zeros((B, n + m)), np.zeros(B, dtype=bool))
        # views of the regions' state and action parts, and the "no element" mask
        self._reg_R = (self.jac.lo[:, :n], self.jac.hi[:, :n])
        self._reg_U = (self.jac.lo[:, n:], self.jac.hi[:, n:])
        self._no_element = np.zeros(B, dtype=bool)
        self._all_valid = False
        self._all_alive = True
        self.prev_region: tuple | None = None
        self.slopes: Slopes | None = None

    # ------------------------------------------------------------------ preparation
    def _prepare_spec(self, spec, state_names, symbols) -> None:
        if spec is not None and tuple(getattr(spec, "names", state_names)) != tuple(state_names):
            raise ReachError(
                f"the spec is over the variables {tuple(spec.names)} but the model's states are "
                f"{tuple(state_names)}: parse the spec with the model's state names, in order"
            )
        self.spec = spec
        self.atoms = list(spec.atoms) if spec is not None else []
        self.lin_idx = [i for i, a in enumerate(self.atoms) if a.linear]
        self.poly_idx = [i for i, a in enumerate(self.atoms) if not a.linear]
        n = self.n
        if self.lin_idx:
            Am, Ar, c_hi = _linear_atom_tables(tuple((tuple(self.atoms[i].coeffs_exact), self.atoms[i].const_exact)
                                                     for i in self.lin_idx))
            self.Am = Am
            self.Ar, self.c_hi = np.ascontiguousarray(Ar, dtype=float), np.ascontiguousarray(c_hi, dtype=float)
            self.ar_any = bool(np.any(Ar))
        else:
            self.Am, self.Ar, self.c_hi, self.ar_any = None, np.zeros((0, n)), np.zeros(0), False
        self.n_lin = len(self.lin_idx)
        state_syms = tuple(symbols[:n])
        self.poly_encs = [jit.encode_program(_compile_atom(self.atoms[i].expr, state_syms)) for i in self.poly_idx]
        self.atom_upper = np.full((self.B, self.H + 1, len(self.atoms)), np.inf) if self.atoms else None

    def _prepare_controllers(self) -> None:
        """The gain index of every step, and all steps' stacked rows M = [atoms; K_t], |M| and biases."""
        inp, B = self.inp, self.B
        Hk = inp.K.shape[1]
        self.kidx = np.minimum(inp.t0 + np.arange(self.H), Hk - 1)
        steps = len(self.kidx)
        self.same = np.zeros(steps, dtype=bool)  # the gain of step t equals the previous step's (every element)
        if steps > 1:
            a_, b_ = self.kidx[1:], self.kidx[:-1]
            self.same[1:] = (a_ == b_) | (np.all(inp.K[:, a_] == inp.K[:, b_], axis=(0, 2, 3))
                                          & np.all(inp.b[:, a_] == inp.b[:, b_], axis=(0, 2)))
        Kst = np.moveaxis(inp.K[:, self.kidx], 1, 0)  # (steps, B, m, n)
        self.M_steps = np.ascontiguousarray(Kst if not self.n_lin else np.concatenate(
            [np.broadcast_to(self.Am, (steps, B, self.n_lin, self.n)), Kst], axis=2))
        self.aM_steps = np.abs(self.M_steps)
        self.b_steps = np.ascontiguousarray(np.moveaxis(inp.b[:, self.kidx], 1, 0))  # (steps, B, m)

    def initial_set(self) -> tuple[SymbolicSet, np.ndarray, np.ndarray]:
        """p_0 = c + r z with c = fl(mid) and r = next_up(max(hi - c, c - lo)) (0 where the side is a point),
        G_0 = 0; returns the set and (c, r)."""
        boxes = self.inp.boxes
        center = boxes[..., 0] * 0.5 + boxes[..., 1] * 0.5
        half = np.maximum(boxes[..., 1] - center, center - boxes[..., 0])
        # a difference rounds to 0 only when it is exactly 0 (gradual underflow): then the side is the point
        # c itself and its scale is 0 (no subnormal coefficients, which are slow in hardware)
        scale = np.where(half == 0.0, 0.0, next_up(half))
        p = np.zeros((self.B, self.n, self.N))
        p[:, :, 0] = center
        p[:, np.arange(self.n), self.Bs.linear_index] = scale
        G = np.zeros((self.B, self.n, self.Q * self.n))
        return SymbolicSet(p, G, np.zeros((self.B, self.n)), 0), center, scale

    # ------------------------------------------------------------------ §6, §7: the box, the atoms, the controller
    def observe(self, t: int, S: SymbolicSet, box: tuple | None = None) -> Observation:
        """The box of S (reported as ``box`` where given), the atom bounds of step t (into ``atom_upper``) and
        the controller's TM for step t with its saturation pattern."""
        m, n = self.m, self.n
        ti = min(t, len(self.kidx) - 1)
        has_ctl = bool(m and t < self.H)
        bt = self.b_steps[ti] if m else self.zero_ur
        box_lo, box_hi = (np.ascontiguousarray(box[0], dtype=float), np.ascontiguousarray(box[1], dtype=float)) \
            if box is not None else (self.zero_rad, self.zero_rad)
        Rlo, Rhi, lo, hi, big, vals, vc, vrad, Vlo, Vhi, _bv, Ulo, Uhi, _inside, code, all_inside = jit.observe(
            S.p, S.G, S.used, S.g, self.M_steps[ti], self.aM_steps[ti], self.n_lin, self.gn, self.Ar, self.ar_any,
            self.c_hi, bt, has_ctl, box_lo, box_hi, box is not None, self.inp.low, self.inp.high,
            float(self.opt.divergence), self.Bs.oddf, self.upf, self.upf_q, self.eta)
        if self.atoms:
            self._record_atoms(t, S, vals)
        ctl = ControllerTM(vc, vrad, Vlo, Vhi, Ulo, Uhi, code, bool(all_inside)) if has_ctl else None
        return Observation(Rlo, Rhi, lo, hi, big, ctl)

    def _record_atoms(self, t: int, S: SymbolicSet, lin_vals: np.ndarray) -> None:
        """Upper bounds of every atom over the set: linear ones from ``observe``, polynomial ones as the upper
        end of the range of their program run on the TMs (p, g)."""
        if not self.poly_idx:
            allv = lin_vals
        else:
            allv = np.full((self.B, len(self.atoms)), np.inf)
            if self.n_lin:
                allv[:, self.lin_idx] = lin_vals
            for j, enc in zip(self.poly_idx, self.poly_encs):
                c, r, _, _, _ = jit.run_program(*enc, S.p, np.ascontiguousarray(S.g), self.zero_u, self.zero_ur,
                                                *self.tabs, 0.0, False)
                hi = jit.tm_range(c, r, self.Bs.oddf, self.upf, self.eta)[1][:, 0]
                allv[:, j] = np.where(hi == hi, hi, np.inf)  # NaN: not computed, the trivial bound
        self.atom_upper[:, t] = allv if self._all_alive else np.where(self.alive[:, None], allv, np.inf)

    # ------------------------------------------------------------------ §6 polynomial part
    def saturate(self, ctl: ControllerTM | None) -> tuple[np.ndarray, np.ndarray]:
        """The TMs of u = clip(v, low, high) on the polynomial part (v = K_t p + b_t)."""
        if ctl is None:
            return self.zero_u, self.zero_ur
        if ctl.all_inside:  # then also the range of v is inside
            return ctl.coef, ctl.rad
        vlo, vhi = jit.tm_range(ctl.coef, ctl.rad, self.Bs.oddf, self.upf, self.eta)
        return jit.saturate(ctl.coef, ctl.rad, vlo, vhi, self.inp.low, self.inp.high, self.upf, self.eta)

    def image(self, S: SymbolicSet, uc: np.ndarray, ur: np.ndarray) -> tuple:
        """The TMs (q, R_q) of f(p(z), u(z)), the cutoff swept into R_q (with ``rescale`` relative to each
        output's magnitude: Flow*'s normalised units, §6a); also the may-vanish-denominator mask and the range
        [qlo, qhi] of q. Returns qc, qr, bad, qlo, qhi."""
        return jit.run_program(*self.enc, S.p, self.zero_rad, uc, ur, *self.tabs, float(self.opt.cutoff),
                               bool(self.opt.rescale))

    # ------------------------------------------------------------------ §6 slopes
    def update_jacobian(self, obs: Observation) -> np.ndarray:
        """Re-evaluate the interval Jacobians of the elements whose step box R x U left the region they were
        evaluated over (padded by ``jac_pad``, stretched by ``jac_lookahead`` times the last move); an element
        whose padded region contains a vanishing denominator is evaluated on R x U itself. Returns the
        elements whose denominator may vanish on R x U."""
        n, m, J = self.n, self.m, self.jac
        ctl = obs.controller
        prev = self.prev_region
        self.prev_region = (obs.Rlo, obs.Rhi, ctl) if m else (obs.Rlo, obs.Rhi, None)
        Rin_lo, Rin_hi = (obs.Rlo >= self._reg_R[0]), (obs.Rhi <= self._reg_R[1])  # NaN: not inside
        if m:
            Uin_lo, Uin_hi = (ctl.Ulo >= self._reg_U[0]), (ctl.Uhi <= self._reg_U[1])
        if self._all_valid and Rin_lo.all() and Rin_hi.all() and (not m or (Uin_lo.all() and Uin_hi.all())):
            return self._no_element  # every element stays inside its region
        inside = np.logical_and.reduce(Rin_lo & Rin_hi, axis=1)
        if m:
            inside &= np.logical_and.reduce(Uin_lo & Uin_hi, axis=1)
        need = ~(J.valid & inside)
        need &= self.alive
        if not need.any():
            return need
        # every element: slices (views, written in place by the kernel); else the elements that need it
        idx = slice(None) if need.all() else np.flatnonzero(need)
        lo, hi = self._region(obs.Rlo, obs.Rhi, ctl, idx)
        pad = self.opt.jac_pad
        if pad > 0:
            shift = None
            if self.lookahead > 0 and prev is not None:  # stretch along the last step's moves
                plo_prev, phi_prev = self._region(prev[0], prev[1], prev[2], idx)
                shift = _stretch(lo, hi, plo_prev, phi_prev, self.lookahead, JAC_STRETCH_MAX)
            if m:
                sr = su = None
                if shift is not None:
                    sr, su = (shift[0][:, :n], shift[1][:, :n]), (shift[0][:, n:], shift[1][:, n:])
                rlo, rhi = _padded(lo[:, :n], hi[:, :n], pad, sr)
                ulo, uhi = _padded(lo[:, n:], hi[:, n:], pad, su, self.inp.low, self.inp.high)
                plo, phi = np.concatenate([rlo, ulo], axis=1), np.concatenate([rhi, uhi], axis=1)
            else:
                plo, phi = _padded(lo, hi, pad, shift)
            jbad = self._evaluate(idx, plo, phi)
            if jbad.any():  # the padded region may contain a vanishing denominator: the step box itself
                retry = np.flatnonzero(jbad)
                plo[retry], phi[retry] = lo[retry], hi[retry]
                sub = retry if isinstance(idx, slice) else idx[retry]
                jbad[retry] = self._evaluate(sub, lo[retry], hi[retry])
            lo, hi = plo, phi
        else:
            jbad = self._evaluate(idx, lo, hi)
        J.lo[idx], J.hi[idx] = lo, hi
        J.valid[idx] = True
        self._all_valid = bool(J.valid.all())
        J.evaluations += 1
        if isinstance(idx, slice):
            return jbad
        bad = np.zeros(self.B, dtype=bool)
        bad[idx] = jbad
        return bad

    def _region(self, Rlo, Rhi, ctl, idx) -> tuple[np.ndarray, np.ndarray]:
        """The boxes R x U (over states and actions) of elements ``idx`` (an index array or a slice)."""
        if not self.m:
            return Rlo[idx], Rhi[idx]
        return np.concatenate([Rlo[idx], ctl.Ulo[idx]], axis=1), np.concatenate([Rhi[idx], ctl.Uhi[idx]], axis=1)

    def _evaluate(self, idx, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Interval Jacobians of elements ``idx`` over the boxes [lo, hi] (over states and actions)."""
        whole = isinstance(idx, slice)
        Jlo, Jhi = (self.jac.Jlo, self.jac.Jhi) if whole else (self.jac.Jlo[idx], self.jac.Jhi[idx])
        jbad = jit.run_interval_program(*self.jac_enc, np.ascontiguousarray(lo), np.ascontiguousarray(hi),
                                        self.cm.jac_rows, self.cm.jac_cols, Jlo, Jhi)
        if not whole:
            self.jac.Jlo[idx], self.jac.Jhi[idx] = Jlo, Jhi
        return jbad

    def update_slopes(self, t: int, ctl: ControllerTM | None) -> Slopes:
        """Phi and JrP of step t, recomputed when the Jacobians, the gain or the saturation pattern changed
        (the kernel computes each element from its own numbers, so recomputing an unchanged element gives the
        same matrices)."""
        kt = int(self.kidx[t])
        sl = self.slopes
        code = ctl.code if ctl is not None else np.zeros((self.B, 0), dtype=np.int8)
        all_inside = ctl.all_inside if ctl is not None else True
        key = (self.jac.evaluations, kt if t == 0 or not self.same[t] or sl is None else sl.key[1])
        if sl is not None and key == sl.key and (all_inside and sl.all_inside or np.array_equal(code, sl.code)):
            return sl
        Phi, JrP, bad = jit.phi_update(self.jac.Jlo, self.jac.Jhi, np.ascontiguousarray(self.inp.K[:, kt]), code,
                                       all_inside, self.n, self.gm, self.gn, self.upf, self.eta)
        self.slopes = Slopes(Phi, JrP, bad, key, code, all_inside)
        return self.slopes

    # ------------------------------------------------------------------ §6 symbolic remainder, state clip
    def advance(self, t: int, S: SymbolicSet, spare: np.ndarray, sl: Slopes,
                q: tuple) -> tuple[SymbolicSet, np.ndarray]:
        """X_{t+1} = { q(z) + [Phi G_t, diag(r)] e } written into ``spare``; returns it and the elements whose
        box leaves the state clip box."""
        qc, qr, _bad, qlo, qhi = q
        gnew, leave = jit.remainder_update(sl.Phi, sl.JrP, S.G, spare, t, self.Q, qr, S.g, self.inp.eps, qlo, qhi,
                                           self.clip_lo, self.clip_hi, self.has_clip, self.upf, self.upf_q,
                                           self.eta)
        return SymbolicSet(qc, spare, gnew, min(t + 1, self.Q) * self.n), leave

    def clip_states(self, t: int, S: SymbolicSet, leave: np.ndarray) -> SymbolicSet:
        """Elements whose set leaves the clip box: re-expressed as the one TM (q, g), clipped, the queue
        restarted with the clipped TM's remainder."""
        if not (self.has_clip and leave.any()):
            return S
        lo, hi = jit.tm_range(S.p, S.g, self.Bs.oddf, self.upf, self.eta)
        cc, cr = jit.saturate(S.p, S.g, lo, hi, self.clip_lo, self.clip_hi, self.upf, self.eta)
        p = np.where(leave[:, None, None], cc, S.p)
        li = np.flatnonzero(leave)
        diag = np.arange(self.n)
        w = t % self.Q
        S.G[li] = 0.0
        S.G[li[:, None], diag[None, :], w * self.n + diag[None, :]] = cr[li]
        g = np.where(leave[:, None], self.Bs.up(cr), S.g)
        return SymbolicSet(p, S.G, g, S.used)

    # ------------------------------------------------------------------ failures
    def record_failures(self, t: int, denominator: np.ndarray, diverged: np.ndarray) -> np.ndarray:
        """Mark the alive elements with a bound that could not be computed at step t (a denominator that may
        vanish; a set that is not finite, beyond ``divergence``, or non-finite slopes); returns them."""
        newly = denominator | diverged
        if not newly.any():
            return newly
        newly &= self.alive
        for i in np.flatnonzero(newly):
            self.status[i] = Status.DENOMINATOR if denominator[i] else Status.DIVERGED
            self.failed[i] = t
            log.debug("reach: element %d %s at step %d", i, self.status[i], t)
        self.alive &= ~newly
        self._all_alive = bool(self.alive.all())
        return newly

    def keep(self, S: SymbolicSet, center: np.ndarray, scale: np.ndarray) -> None:
        if self.tms is not None:
            for i in range(self.B):
                self.tms[i].append(StepTM(S.p[i].copy(), S.g[i].copy(), self.Bs.exponents, center[i], scale[i]))

    # ------------------------------------------------------------------ the loop
    def run(self) -> BatchReachResult:
        start = time.perf_counter()
        S, center, scale = self.initial_set()
        spare = np.zeros_like(S.G)
        obs = self.observe(0, S, (self.inp.boxes[..., 0], self.inp.boxes[..., 1]))
        self.keep(S, center, scale)
        for t in range(self.H):
            ctl = obs.controller
            uc, ur = self.saturate(ctl)
            q = self.image(S, uc, ur)
            denom = q[2]  # a fresh array of the kernel
            if self.cm.jac is not None:
                denom |= self.update_jacobian(obs)
            sl = self.update_slopes(t, ctl)
            S_next, leave = self.advance(t, S, spare, sl, q)
            S_next = self.clip_states(t, S_next, leave)
            spare, S = S.G, S_next
            obs = self.observe(t + 1, S)
            newly = self.record_failures(t + 1, denom, obs.big | sl.bad)
            if newly.any():
                dead = ~self.alive
                S.p[dead] = 0.0
                S.G[dead] = 0.0
                S.g[dead] = 0.0
                lo = np.where(dead[:, None], -np.inf, obs.lo)
                hi = np.where(dead[:, None], np.inf, obs.hi)
                obs = self.observe(t + 1, S, (lo, hi))
            self.boxes[:, t + 1, :, 0] = obs.lo
            self.boxes[:, t + 1, :, 1] = obs.hi
            self.keep(S, center, scale)
            if not self.alive.any():
                self.boxes[:, t + 2:, :, 0] = -np.inf
                self.boxes[:, t + 2:, :, 1] = np.inf
                break
        return self.result(time.perf_counter() - start)

    def result(self, seconds: float) -> BatchReachResult:
        loss = step_loss = None
        if self.atoms:
            step_loss = np.asarray(self.spec.combine(self.atom_upper), dtype=float)
            loss = np.max(step_loss[:, 1:], axis=1)
            loss = np.where(np.array([s == Status.OK for s in self.status]), loss, np.inf)
        log.debug("reach: %d Jacobian evaluations over %d steps", self.jac.evaluations, self.H)
        return BatchReachResult(boxes=self.boxes, status=self.status, failed_step=self.failed, seconds=seconds,
                                loss=loss, step_loss=step_loss, atom_upper=self.atom_upper, tms=self.tms)


def _options(options: ReachOptions | None, kwargs: dict) -> ReachOptions:
    if options is not None and not isinstance(options, ReachOptions):
        raise ReachError(f"options must be a velm.reach.ReachOptions, got {type(options).__name__}")
    return ReachOptions.from_kwargs(options, **kwargs) if kwargs else (options or ReachOptions())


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
    options: ReachOptions | None = None,
    state_clip: tuple[Any, Any] | None = None,
    keep_tms: bool = False,
    t0: int = 0,
    **option_kwargs: Any,
) -> BatchReachResult:
    """Reachable-set enclosures for B controllers and/or B initial boxes in one vectorised computation.

    K: (B, H, m, n), b: (B, H, m); step t uses index min(t0 + t, H - 1). init_boxes: (n, 2) shared or
    (B, n, 2). Returns boxes (B, horizon + 1, n, 2); with ``spec`` also sound per-step atom upper bounds
    computed on the Taylor models, the per-step loss and the loss over steps 1..horizon.

    ``options`` (:class:`ReachOptions`) tunes the engine; its fields may also be given as keywords
    (``order=3``), which replace those of ``options``. Every argument is checked
    (``ReachError`` naming it). Each element's result is independent of the rest of its batch.
    """
    opts = _options(options, option_kwargs)
    cm = compile_model(model)
    inp = check_inputs(cm.n, cm.m, model.eps, K, b, low, high, init_boxes, horizon, t0, state_clip)
    engine = _Engine(cm, inp, opts, spec, model.state_names, tuple(model.symbols), bool(keep_tms))
    with np.errstate(all="ignore"):
        return engine.run()


def reach(
    model: Any,
    controller: Any,
    init_box: Any,
    horizon: int,
    *,
    spec: Any = None,
    options: ReachOptions | None = None,
    state_clip: tuple[Any, Any] | None = None,
    keep_tms: bool = False,
    t0: int = 0,
    split: int | None = None,
    **option_kwargs: Any,
) -> ReachResult:
    """Reachable-set enclosure of one closed loop (see :func:`reach_batch`).

    With ``split`` (parts per dimension) and a ``spec``: when the loss on the whole box is not 0 (the check
    is inconclusive) or the enclosure diverged, the initial box is split into ``split**n`` sub-boxes that run
    as one batch; boxes are then the hulls, atom bounds the maxima over the sub-boxes.
    """
    start = time.perf_counter()
    opts = _options(options, option_kwargs)
    if split is not None and (isinstance(split, bool) or not isinstance(split, int) or split < 1):
        raise ReachError(f"split must be a positive integer or None, got {split!r}")
    common = dict(spec=spec, options=opts, state_clip=state_clip, t0=t0)
    K = np.asarray(controller.K)[None]
    b = np.asarray(controller.b)[None]
    res = reach_batch(model, K, b, controller.low, controller.high, init_box, horizon, keep_tms=keep_tms, **common)
    one = res.item(0)
    inconclusive = spec is not None and ((one.status == Status.OK and one.loss > 0) or one.status == Status.DIVERGED)
    if split is not None and split > 1 and inconclusive:
        parts = split_box(init_box, split)
        sub = reach_batch(model, K, b, controller.low, controller.high, parts, horizon, **common)
        one = _merge(sub, spec)
        one.parts = len(parts)
    one.seconds = time.perf_counter() - start
    return one


def _merge(sub: BatchReachResult, spec: Any) -> ReachResult:
    boxes = np.stack([sub.boxes[:, :, :, 0].min(axis=0), sub.boxes[:, :, :, 1].max(axis=0)], axis=-1)
    bad = [s for s in sub.status if s != Status.OK]
    steps = [f for f in sub.failed_step if f is not None]
    atom_upper = sub.atom_upper.max(axis=0)
    step_loss = np.asarray(spec.combine(atom_upper), dtype=float)
    loss = float(np.max(step_loss[1:])) if len(step_loss) > 1 else 0.0
    status = bad[0] if bad else Status.OK
    if bad:
        loss = np.inf
    return ReachResult(boxes=boxes, status=status, failed_step=min(steps) if steps else None,
                       seconds=sub.seconds, atom_upper=atom_upper, step_loss=step_loss, loss=loss)
