"""Batched Python entry points to the compiled TM kernels of ``velm.reach.jit`` (for the tests): each applies
one kernel element by element and returns a :class:`reference_tm.TM`."""

from __future__ import annotations

import numpy as np

from reference_tm import TM
from velm.reach import jit
from velm.reach.tm import Basis


def eval_poly(Bs: Basis, coef: np.ndarray, z: np.ndarray) -> np.ndarray:
    """p(z) in floating point for points z (P, n) (not rigorous; for sampling)."""
    mon = np.prod(z[:, None, :] ** Bs.exponents[None, :, :], axis=-1)  # (P, N)
    return coef @ mon.T


def _tabs(Bs: Basis):
    deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta = Bs.tables()
    return deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta


def mul(Bs: Basis, a: TM, b: TM) -> TM:
    deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta = _tabs(Bs)
    out = np.empty_like(a.coef)
    rad = np.empty(len(a.rad))
    for i in range(len(a.rad)):
        rad[i] = jit._mul(a.coef[i], a.rad[i], b.coef[i], b.rad[i], out[i], deg, pi, pj, tt, K, g_mul, upf, eta)
    return TM(out, rad)


def sin_cos(Bs: Basis, a: TM, which: str) -> TM:
    deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta = _tabs(Bs)
    out = np.empty_like(a.coef)
    junk = np.empty(Bs.N)
    rad = np.empty(len(a.rad))
    for i in range(len(a.rad)):
        s_out = out[i] if which == "sin" else junk
        c_out = out[i] if which == "cos" else junk
        rs, rc = jit._sin_cos(a.coef[i], a.rad[i], s_out, c_out, which == "sin", which == "cos", deg, pi, pj, tt,
                              oddf, fact, K, g_mul, upf, eta)
        rad[i] = rs if which == "sin" else rc
    return TM(out, rad)


def exp(Bs: Basis, a: TM) -> TM:
    deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta = _tabs(Bs)
    out = np.empty_like(a.coef)
    rad = np.empty(len(a.rad))
    for i in range(len(a.rad)):
        rad[i] = jit._exp(a.coef[i], a.rad[i], out[i], deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta)
    return TM(out, rad)


def reciprocal(Bs: Basis, a: TM) -> tuple[TM, np.ndarray]:
    deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta = _tabs(Bs)
    out = np.empty_like(a.coef)
    rad = np.empty(len(a.rad))
    bad = np.zeros(len(a.rad), dtype=bool)
    for i in range(len(a.rad)):
        rad[i], bad[i] = jit._reciprocal(a.coef[i], a.rad[i], out[i], deg, pi, pj, tt, oddf, fact, K, g_mul, upf,
                                         eta)
    return TM(out, rad), bad


def power(Bs: Basis, F: TM, j: int) -> TM:
    """F^j (F without constant term) through the series kernel with the single coefficient 1 at j."""
    deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta = _tabs(Bs)
    out = np.empty_like(F.coef)
    rad = np.empty(len(F.rad))
    mid = np.zeros(j + 1)
    mid[j] = 1.0
    for i in range(len(F.rad)):
        rad[i] = jit._series(F.coef[i], F.rad[i], mid, np.zeros(j + 1), 0.0, j, out[i], deg, pi, pj, tt, K, g_mul,
                             upf, eta)
    return TM(out, rad)


def tm_range(Bs: Basis, t: TM) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = jit.tm_range(t.coef[:, None, :], t.rad[:, None], Bs.oddf, Bs.upf, Bs.eta)
    return lo[:, 0], hi[:, 0]


def clip(Bs: Basis, t: TM, low: float, high: float) -> TM:
    lo, hi = jit.tm_range(t.coef[:, None, :], t.rad[:, None], Bs.oddf, Bs.upf, Bs.eta)
    c, r = jit.saturate(np.ascontiguousarray(t.coef[:, None, :]), np.ascontiguousarray(t.rad[:, None]), lo, hi,
                        np.array([low], dtype=float), np.array([high], dtype=float), Bs.upf, Bs.eta)
    return TM(c[:, 0], r[:, 0])


def run_program(prog, Bs: Basis, coef: np.ndarray, rad: np.ndarray, n_state: int, cutoff: float = 0.0,
                rescale: bool = False):
    """Run a ``linear_head`` program on stacked input TMs (S, n_in, N), the first ``n_state`` as states and
    the rest as actions. Returns coef, rad, bad, lo, hi."""
    pc, uc = np.ascontiguousarray(coef[:, :n_state]), np.ascontiguousarray(coef[:, n_state:])
    pr, ur = np.ascontiguousarray(rad[:, :n_state]), np.ascontiguousarray(rad[:, n_state:])
    return jit.run_program(*jit.encode_program(prog), pc, pr, uc, ur, *Bs.tables(), cutoff, rescale)
