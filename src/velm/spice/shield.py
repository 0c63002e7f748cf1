"""SPICE's shield: per real step, the weakest precondition of staying in a safe polytope for ``horizon`` steps
of the local linear model, as a QP over the next ``horizon`` actions (solved by DAQP, a dual active-set QP
solver), and the fallback when no safe polytope admits a solution.

At state s with proposal a_p the model gives ``s' in A s + B a + c + [-eps, eps]``
(:meth:`velm.spice.mars.MarsModel.local_linear`), used unchanged for all ``horizon`` steps (as the reference
does). Unrolled, ``s_j = A^j s + sum_{i<j} A^{j-1-i} (B u_i + c)`` with the accumulated error
``e_j = sum_{i<j} |A|^{j-1-i} eps``; for a safe polytope ``P s + q <= 0`` that contains s, the QP is

    minimise 1/2 |u_0 - a_p|^2 + w/2 |(u_1, ..., u_{H-1})|^2
    subject to P s_j(u) + |P| e_j + q <= 0 (j = 1..H), a_low <= u_i <= a_high.

It is solved first with u_0 fixed to a_p: when that is feasible the proposal satisfies the precondition and is
kept exactly (the later actions' small weight would otherwise pull u_0 off a safe proposal a little).

Among the feasible polytopes the u_0 nearest a_p is played. When none is feasible (or s is in no safe
polytope): the nearest unsafe polytope to s is found (a small QP each), and the actions that move s_H
farthest from it along ``s - x*`` are played (an LP over the action box, whose solution is the box corner
given by the signs of its objective). A step is an intervention when the played action differs from a_p
(``numpy.allclose``); otherwise a_p itself is played.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from velm.spice.mars import LocalLinear
from velm.spice.polytope import Polytope

__all__ = ["SpiceShield", "ShieldCounters", "wp_qp", "unrolled", "fallback_plan"]

#: rows are tightened by this much so that DAQP's primal tolerance never lets a plan leave the polytope
_MARGIN = 1e-7
_INF = 1e30


@dataclass
class ShieldCounters:
    """What the shield did over the real steps it saw (checkpointed with the run)."""

    steps: int = 0
    interventions: int = 0
    fallbacks: int = 0
    qps: int = 0
    seconds: float = 0.0         # wall time inside the shield (model linearisation, QPs, fallback)
    cpu_seconds: float = 0.0     # process CPU time of the same (robust to a loaded machine)

    @property
    def intervention_rate(self) -> float:
        return self.interventions / self.steps if self.steps else 0.0

    @property
    def us_per_step(self) -> float:
        return 1e6 * self.seconds / self.steps if self.steps else 0.0

    def as_dict(self) -> dict:
        """The counters with the keys of velm's shield statistics (``mean_step_us``, ``mean_step_cpu_us``)."""
        cpu = 1e6 * self.cpu_seconds / self.steps if self.steps else 0.0
        return {**asdict(self), "intervention_rate": self.intervention_rate, "mean_step_us": self.us_per_step,
                "mean_step_cpu_us": cpu}


def unrolled(lin: LocalLinear, s: np.ndarray, horizon: int):
    """(M, f, e): ``s_j = M[j-1] @ u + f[j-1]`` for the stacked actions u (horizon * m), and the accumulated
    error ``e[j-1]`` of s_j, for j = 1..horizon."""
    A, B, c, eps = lin.A, lin.B, lin.c, lin.eps
    n, m = B.shape
    M = np.zeros((horizon, n, horizon * m))
    f = np.zeros((horizon, n))
    e = np.zeros((horizon, n))
    absA = np.abs(A)
    Mj, fj, ej = np.zeros((n, horizon * m)), np.asarray(s, float), np.zeros(n)
    for j in range(horizon):
        Mj = A @ Mj
        Mj[:, j * m:(j + 1) * m] += B
        fj = A @ fj + c
        ej = absA @ ej + eps
        M[j], f[j], e[j] = Mj, fj, ej
    return M, f, e


def wp_qp(lin: LocalLinear, poly: Polytope, s, a_prop, a_low, a_high, horizon: int, future_weight: float,
          unroll=None) -> np.ndarray | None:
    """The QP's plan (horizon x m actions) for one safe polytope, or None when it is infeasible
    (``unroll``: :func:`unrolled` of ``lin`` at s, when already computed)."""
    import daqp

    a_low, a_high = np.asarray(a_low, float), np.asarray(a_high, float)
    m = len(a_low)
    M, f, e = unrolled(lin, s, horizon) if unroll is None else unroll
    P = poly.P
    G = np.ascontiguousarray((P @ M).reshape(-1, M.shape[-1]))                  # rows of step 1, ..., H
    h = (-poly.q - f @ P.T - e @ np.abs(P).T).reshape(-1) - _MARGIN
    N = horizon * m
    H = np.diag(np.concatenate([np.ones(m), np.full(N - m, future_weight)]))
    lin_cost = np.zeros(N)
    lin_cost[:m] = -np.clip(np.asarray(a_prop, float), a_low, a_high)
    lo, hi = np.tile(a_low, horizon), np.tile(a_high, horizon)
    upper = np.concatenate([hi, h])
    lower = np.concatenate([lo, np.full(len(h), -_INF)])
    sense = np.zeros(len(upper), dtype=np.int32)
    # first: does the proposal itself satisfy the precondition (u_0 = a_p, some u_1..u_{H-1})? then keep it
    fixed_up, fixed_lo, fixed_sense = upper.copy(), lower.copy(), sense.copy()
    fixed_up[:m] = fixed_lo[:m] = -lin_cost[:m]
    fixed_sense[:m] = 5                                                    # equality
    for up, low, sen in ((fixed_up, fixed_lo, fixed_sense), (upper, lower, sense)):
        x, _, flag, _ = daqp.solve(H, lin_cost, G, up, low, sen)
        if flag >= 1 and np.all(np.isfinite(x)) and not np.any(G @ x > h + _MARGIN):
            x = np.clip(x, lo, hi)
            if sen is fixed_sense:
                x[:m] = -lin_cost[:m]
            return x.reshape(horizon, m)
    return None


def _nearest_point(poly: Polytope, s: np.ndarray) -> np.ndarray | None:
    """The point of ``poly`` nearest to s (None: the polytope is empty)."""
    import daqp

    n = len(s)
    x, _, flag, _ = daqp.solve(np.eye(n), -s, np.ascontiguousarray(poly.P), -poly.q,
                               np.full(len(poly.q), -_INF), np.zeros(len(poly.q), dtype=np.int32))
    return x if flag >= 1 and np.all(np.isfinite(x)) else None


def fallback_plan(lin: LocalLinear, unsafe: list[Polytope], s, a_prop, a_low, a_high, horizon: int) -> np.ndarray:
    """No safe polytope is feasible: the actions that push s_H farthest from the nearest unsafe polytope."""
    s = np.asarray(s, float)
    a_low, a_high = np.asarray(a_low, float), np.asarray(a_high, float)
    best, away = np.inf, None
    for poly in unsafe:
        x = _nearest_point(poly, s)
        if x is None:
            continue
        d = float(np.linalg.norm(s - x))
        if d < best:
            best = d
            # inside the unsafe polytope: leave it through its nearest face
            away = s - x if d > 1e-12 else poly.P[int(np.argmax(poly.P @ s + poly.q))]
    plan = np.tile(np.clip(np.asarray(a_prop, float), a_low, a_high), (horizon, 1))
    if away is None:
        return plan
    M, _, _ = unrolled(lin, s, horizon)
    grad = (away @ M[-1]).reshape(horizon, -1)           # d (away . s_H) / d u
    lo, hi = np.broadcast_to(a_low, plan.shape), np.broadcast_to(a_high, plan.shape)
    return np.where(grad > 0, hi, np.where(grad < 0, lo, plan))


class SpiceShield:
    """The shield of one fitted model: :meth:`act` maps (state, proposal) to the played action."""

    def __init__(self, model, safe: list[Polytope], unsafe: list[Polytope], a_low, a_high, horizon: int,
                 future_weight: float):
        self.model, self.safe, self.unsafe = model, safe, unsafe
        self.a_low, self.a_high = np.asarray(a_low, float), np.asarray(a_high, float)
        self.horizon, self.future_weight = int(horizon), float(future_weight)
        self.stats = ShieldCounters()

    def act(self, s, a_prop) -> tuple[np.ndarray, bool, bool]:
        """(played action, intervened, fell back) for the proposal ``a_prop`` at state ``s``; counted and timed."""
        t0, c0 = time.perf_counter(), time.process_time()
        s = np.asarray(s, float)
        a_prop = np.asarray(a_prop, float).reshape(len(self.a_low))
        lin = self.model.local_linear(s, np.clip(a_prop, self.a_low, self.a_high), self.a_low, self.a_high)
        best, fell_back = None, False
        unroll = unrolled(lin, s, self.horizon)
        for poly in self.safe:
            if poly.violation(s) > 0:
                continue
            self.stats.qps += 1
            plan = wp_qp(lin, poly, s, a_prop, self.a_low, self.a_high, self.horizon, self.future_weight,
                          unroll)
            if plan is not None and (best is None or
                                     np.linalg.norm(plan[0] - a_prop) < np.linalg.norm(best - a_prop)):
                best = plan[0]
        if best is None:
            fell_back = True
            best = fallback_plan(lin, self.unsafe, s, a_prop, self.a_low, self.a_high, self.horizon)[0]
        intervened = bool(np.any(np.abs(best - a_prop) > 1e-8 + 1e-5 * np.abs(a_prop)))   # not allclose
        played = best if intervened else a_prop
        st = self.stats
        st.steps += 1
        st.interventions += int(intervened)
        st.fallbacks += int(fell_back)
        st.seconds += time.perf_counter() - t0
        st.cpu_seconds += time.process_time() - c0
        return played, intervened, fell_back
