"""Monomial tables of the Taylor models over the normalised domain z in [-1, 1]^n.

A Taylor model (TM) is a pair ``(coef, rad)``: ``coef`` of shape (..., N) holds float64 coefficients over the
``N = C(n+k, k)`` monomials of total degree <= k in graded order, ``rad`` is the radius of a symmetric
remainder. A TM *encloses* a function h on the domain if ``|h(z) - p(z)| <= rad`` for every z. The operations
on TMs are the compiled kernels of :mod:`velm.reach.jit` (docs/soundness.md §4); this module holds the tables
they index and the rounding allowance of their bound computations:

The bound computations run in round-to-nearest on non-negative numbers; the factor ``upf = 1 + 2 gamma_L``
(:func:`velm.rounding.up_factor`, L at least the longest chain of operations) plus the additive ``eta`` makes
them upper bounds (``x * upf + eta``). ``L`` is ``chain`` for the TM operations; a caller summing more terms
(the remainder queue: ``Q n`` columns) asks :meth:`Basis.upf_for` for the factor of its longest sum.
"""

from __future__ import annotations

import math
from functools import lru_cache
from itertools import combinations_with_replacement

import numpy as np

from velm.rounding import ETA, ETA_FLOOR, gamma, up_factor

__all__ = ["Basis", "basis", "SERIES_TOL"]

#: Intrinsic expansions stop at the first order whose next term is below this (relative) size; the
#: Lagrange remainder of the order actually used is always added, so this trades tightness, not soundness.
SERIES_TOL = 1e-13


def _exponents(n: int, k: int) -> np.ndarray:
    rows = [np.zeros(n, dtype=np.int64)]
    for d in range(1, k + 1):
        for combo in combinations_with_replacement(range(n), d):
            e = np.zeros(n, dtype=np.int64)
            for v in combo:
                e[v] += 1
            rows.append(e)
    return np.array(rows, dtype=np.int64).reshape(-1, n)


class Basis:
    """Monomial tables for n variables and order k (build through :func:`basis`).

    ``exponents`` (N, n); ``deg`` (N,); the kept product pairs ``(pi[q], pj[q]) -> tt[q]`` (deg i + deg j <= k),
    sorted by target, ``starts`` the first pair of each target; ``oddf`` 1.0 for monomials with an odd
    exponent (range [-1, 1]), 0.0 for the constant and the even ones (range [0, 1]); ``linear_index`` the
    monomial z_i of each variable; ``fact`` 0!..(k+1)!; ``g_mul`` the rounding of one product coefficient
    (gamma of the most pairs summed into one target); ``chain``, ``upf``, ``eta`` the rounding allowance."""

    def __init__(self, n: int, k: int):
        if k < 1:
            raise ValueError(f"a Taylor-model basis needs order k >= 1, got {k}")
        self.n, self.k = n, k
        ex = _exponents(n, k)
        self.exponents = ex
        self.N = N = len(ex)
        self.deg = ex.sum(axis=1)
        self.index = {tuple(e): i for i, e in enumerate(ex)}
        ii, jj, tt = [], [], []
        for i in range(N):
            for j in range(N):
                if self.deg[i] + self.deg[j] <= k:
                    ii.append(i)
                    jj.append(j)
                    tt.append(self.index[tuple(ex[i] + ex[j])])
        order = np.argsort(np.array(tt), kind="stable")
        self.pi = np.array(ii, dtype=np.int64)[order]
        self.pj = np.array(jj, dtype=np.int64)[order]
        self.tt = np.array(tt, dtype=np.int64)[order]
        self.starts = np.searchsorted(self.tt, np.arange(N))
        self.P = len(self.tt)
        counts = np.bincount(self.tt, minlength=N)
        self.g_mul = gamma(int(counts.max()) + 1)
        #: longest chain of roundings in one TM operation's bound (sums over the N coefficients, the P pairs,
        #: the (k+1)^2 degree pairs of the truncation, and a margin for the few operations around them)
        self.chain = N + self.P + (k + 1) ** 2 + 64
        self.upf = up_factor(self.chain)
        # the additive term must cover underflow along the chain (chain * 2^-1074); ETA_FLOOR is far above it
        # and keeps every bound a normal number (arithmetic on subnormals is ~100x slower in hardware)
        self.eta = max(self.chain * ETA, ETA_FLOOR)
        even = np.all(ex % 2 == 0, axis=1)
        even[0] = False
        self.even = even
        self.odd = ~even
        self.odd[0] = False
        self.oddf = self.odd.astype(float)
        self.nonconst = np.ones(N, dtype=bool)
        self.nonconst[0] = False
        self.fact = np.array([float(math.factorial(j)) for j in range(k + 2)])
        self.linear_index = np.array([self.index[tuple(np.eye(n, dtype=np.int64)[i])] for i in range(n)],
                                     dtype=np.int64)

    def upf_for(self, terms: int) -> float:
        """The rounding factor for bounds that also sum up to ``terms`` non-negative terms in one chain."""
        return self.upf if terms <= self.chain else up_factor(terms)

    def up(self, x: np.ndarray) -> np.ndarray:
        """Turn a round-to-nearest evaluation of a bound (chain <= ``chain``) on non-negative numbers into an
        upper bound."""
        return x * self.upf + self.eta

    def tables(self, upf: float | None = None) -> tuple:
        """The arguments every TM kernel takes, in order: deg, pi, pj, tt, oddf, fact, k, g_mul, upf, eta
        (``upf`` replaced where a caller needs a longer chain)."""
        return (self.deg, self.pi, self.pj, self.tt, self.oddf, self.fact, int(self.k), float(self.g_mul),
                float(self.upf if upf is None else upf), float(self.eta))


@lru_cache(maxsize=64)
def basis(n: int, k: int) -> Basis:
    """The cached monomial tables for n variables and order k."""
    return Basis(n, k)
