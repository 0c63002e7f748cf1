"""The numpy Taylor-model operations: the test oracle of the compiled kernels of ``velm.reach.jit``.

This is the former numpy implementation of the same bounds (docs/soundness.md §4, §5), kept only to be
compared with the kernels **one-sidedly**: built with ``allowance=False`` (the default) its bounds are the
round-to-nearest values of every error term, without the final rounding allowance ``1 + 2 gamma_L`` and the
additive floor, so each production remainder must be >= the reference's (a kernel that drops a term, or
bounds it with a smaller constant, falls below it). Its expansion orders are chosen for the batch maximum:
run it on one element at a time to match the kernels' per-element choices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Sequence

import numpy as np

from velm.interval import Interval
from velm.reach.program import Program, head_tables
from velm.reach.tm import basis
from velm.rounding import LIBM_REL, TINY, TRIG_MAX, U, gamma, next_down, next_up, ops_factor, pow_up

_sum = np.add.reduce
_pow_up = pow_up
SERIES_TOL = 1e-13


@dataclass
class TM:
    """Batched Taylor model: coefficients (..., N) and remainder radius (...)."""

    coef: np.ndarray
    rad: np.ndarray

    def __getitem__(self, key) -> "TM":
        return TM(self.coef[key], self.rad[key])


class ReferenceBasis:
    """The numpy Taylor-model operations (the test oracle of the kernels; see the module docstring)."""

    def __init__(self, n: int, k: int, allowance: bool = False):
        self.n, self.k = n, k
        lib = basis(n, k)  # the monomial and product-pair tables are combinatorics, shared with production
        ex = self.exponents = lib.exponents
        self.N = N = lib.N
        self.deg = lib.deg
        index = self.index = lib.index
        self.pi, self.pj, tt, self.starts = lib.pi, lib.pj, lib.tt, lib.starts
        counts = np.bincount(tt, minlength=N)
        self.small = N * len(tt) <= 4000
        if self.small:
            # multiplication table: (a * b)_t = sum_i a_i b[multab[i, t]], index N standing for a zero
            self.multab = np.full((N, N), N, dtype=np.intp)
            self.multab[self.pi, tt] = self.pj
        self.P = len(tt)
        self.g_mul = gamma(int(counts.max()) + 1)
        self.g_lin = gamma(4)
        # without ``allowance`` the bounds are the round-to-nearest values of the same terms (no final
        # 1 + 2 gamma_L and no additive floor): every production bound must be >= them
        self.upf = lib.upf if allowance else 1.0
        self.eta = lib.eta if allowance else 0.0
        # degree groups and the truncation mask
        D = np.zeros((N, k + 1))
        D[np.arange(N), self.deg] = 1.0
        self.D = D
        self.trunc_mask = (np.add.outer(np.arange(k + 1), np.arange(k + 1)) > k).astype(float)
        even = np.all(ex % 2 == 0, axis=1)
        even[0] = False
        self.even = even
        self.odd = ~even
        self.odd[0] = False
        self.oddf = self.odd.astype(float)
        self.evenf = self.even.astype(float)
        self.nonconst = np.ones(N, dtype=bool)
        self.nonconst[0] = False
        self.fact = np.array([float(math.factorial(j)) for j in range(k + 1)])
        self.alt_sign = np.array([(-1.0) ** j for j in range(k + 1)])
        self._cycle = (np.arange(k + 1) % 4, (np.arange(k + 1) + 1) % 4)
        self.rec_rel = np.array([2.0 * gamma(2 * j + 4) for j in range(k + 1)])
        # poly_bounds as two products: pos @ Wp + neg @ Wn gives (down, up, sum |c|), c = pos - neg
        Wp = np.zeros((N, 3))
        Wp[:, 0] = self.oddf
        Wp[:, 1] = self.oddf + self.evenf
        Wp[:, 2] = 1.0
        Wn = Wp[:, [1, 0, 2]].copy()
        self.Wp, self.Wn = Wp, Wn
        # D with a column of ones: |a| @ D1 gives the degree masses and (last) sum |a|
        self.D1 = np.concatenate([D, np.ones((N, 1))], axis=1)
        self.trunc1 = np.concatenate([self.trunc_mask, np.zeros((1, k + 1))], axis=0)
        self.linear_index = np.array([index[tuple(np.eye(n, dtype=np.int64)[i])] for i in range(n)]) if k >= 1 else None

    # ------------------------------------------------------------------ helpers
    def up(self, x: np.ndarray) -> np.ndarray:
        """Turn a round-to-nearest evaluation of a bound on non-negative numbers into an upper bound."""
        return x * self.upf + self.eta

    def zeros(self, shape: tuple = ()) -> TM:
        return TM(np.zeros(shape + (self.N,)), np.zeros(shape))

    def const(self, mid: Any, rad: Any = 0.0, shape: tuple = ()) -> TM:
        mid = np.broadcast_to(np.asarray(mid, dtype=float), shape)
        c = np.zeros(shape + (self.N,))
        c[..., 0] = mid
        return TM(c, np.broadcast_to(np.asarray(rad, dtype=float), shape).copy())

    def abs_sum(self, coef: np.ndarray) -> np.ndarray:
        return _sum(np.abs(coef), -1)

    def poly_bounds3(self, coef: np.ndarray) -> np.ndarray:
        """(..., 3): upper bounds (down, up, sum |coef|) with p(z) in [c0 - down, c0 + up] on the domain.

        Monomials with only even exponents lie in [0, 1], the others in [-1, 1]: with c = pos - neg
        (pos = max(c, 0), neg = pos - c, both exact and >= 0), down = pos . odd + neg . (odd + even) and
        up = pos . (odd + even) + neg . odd, sums of non-negative terms (two products with ``Wp``, ``Wn``)."""
        pos = np.maximum(coef, 0.0)
        return self.up(pos @ self.Wp + (pos - coef) @ self.Wn)

    def poly_bounds(self, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Upper bounds (down, up) with p(z) in [c0 - down, c0 + up] on the domain."""
        b = self.poly_bounds3(coef)
        return b[..., 0], b[..., 1]

    def range(self, t: TM) -> Interval:
        """A sound enclosure of the TM's values on the domain (polynomial plus remainder)."""
        b = self.poly_bounds3(t.coef)
        return self.range_from(t.coef[..., 0], b, t.rad)

    def range_from(self, c0: np.ndarray, b3: np.ndarray, rad: np.ndarray) -> Interval:
        """The range from the constant terms, ``poly_bounds3`` and the remainder radii."""
        du = self.up(b3[..., :2] + rad[..., None])
        lo = np.nextafter(c0 - du[..., 0], -np.inf)
        hi = np.nextafter(c0 + du[..., 1], np.inf)
        return Interval._raw(lo, hi)

    def dev_mag(self, F: TM) -> np.ndarray:
        """Upper bound of |F| on the domain for a TM without constant term: the magnitude S of its range
        (the even-power-aware bound of :meth:`poly_bounds3`, never above sum |coef|) plus the remainder.
        This is the scale of Flow*'s per-step normalisation x = c0 + S r, |r| <= 1; the intrinsics expand
        around c0 and bound their Lagrange remainders with it."""
        b = self.poly_bounds3(F.coef)
        return self.up(np.maximum(b[..., 0], b[..., 1]) + F.rad)

    def nonconst_range(self, t: TM) -> Interval:
        """Enclosure of t - c0 (the TM without its constant term)."""
        down, upb = self.poly_bounds(t.coef)
        return Interval._raw(-self.up(down + t.rad), self.up(upb + t.rad))

    # ------------------------------------------------------------------ linear operations
    def neg(self, a: TM) -> TM:
        return TM(-a.coef, a.rad)

    def add(self, a: TM, b: TM) -> TM:
        c = a.coef + b.coef
        err = U * self.abs_sum(c)
        return TM(c, self.up(a.rad + b.rad + err))

    def sub(self, a: TM, b: TM) -> TM:
        return self.add(a, self.neg(b))

    def add_const(self, a: TM, mid: np.ndarray, rad: np.ndarray | float = 0.0) -> TM:
        c = a.coef.copy()
        c[..., 0] = c[..., 0] + mid
        err = U * np.abs(c[..., 0])
        return TM(c, self.up(a.rad + rad + err))

    def scale(self, a: TM, mid: np.ndarray, rad: np.ndarray | float = 0.0) -> TM:
        """(mid +- rad) * a for a scalar interval (arrays broadcast over the batch axes)."""
        mid = np.asarray(mid, dtype=float)
        c = a.coef * mid[..., None]
        s = self.abs_sum(a.coef)
        am = np.abs(mid)
        r = am * a.rad + rad * (s + a.rad) + U * am * s
        return TM(c, self.up(r))

    def scale_interval(self, a: TM, iv: Interval) -> TM:
        return self.scale(a, iv.mid, iv.rad)

    def sweep(self, a: TM, cutoff: float | np.ndarray) -> TM:
        """Move the non-constant coefficients below ``cutoff`` in magnitude into the remainder (``cutoff`` may be
        an array broadcasting against the coefficients, e.g. one threshold per TM of shape (..., 1))."""
        if isinstance(cutoff, (int, float)) and cutoff <= 0:
            return a
        ac = np.abs(a.coef)
        small = ac < cutoff
        small[..., 0] = False
        if not np.logical_or.reduce(small, axis=None):
            return a
        swept = _sum(np.where(small, ac, 0.0), -1)
        return TM(np.where(small, 0.0, a.coef), self.up(a.rad + swept))

    # ------------------------------------------------------------------ product
    def mul(self, a: TM, b: TM, bD: np.ndarray | None = None) -> TM:
        """a * b; ``bD`` optionally passes the precomputed ``|b| @ D1`` of b (reused by powers)."""
        if self.small:  # a @ M(b), M(b)[i, t] = b_j for the pair (i, j) -> t, else 0 (the same products)
            c = (a.coef[..., None, :] @ self.mulmat(b.coef))[..., 0, :]
        else:
            c = np.add.reduceat(a.coef[..., self.pi] * b.coef[..., self.pj], self.starts, axis=-1)
        A = np.abs(a.coef) @ self.D1  # degree masses, then sum |a|
        B = np.abs(b.coef) @ self.D1 if bD is None else bD
        sa, sb = A[..., -1], B[..., -1]
        # dropped pairs sum_{d1+d2>k} A_d1 B_d2; rounding g_mul sa sb; cross terms sa rb + sb ra + ra rb
        trunc = _sum((A @ self.trunc1) * B[..., :-1], -1)
        rest = sa * (self.g_mul * sb + b.rad) + a.rad * (sb + b.rad)
        return TM(c, self.up(trunc + rest))

    def mulmat(self, bc: np.ndarray) -> np.ndarray:
        """(..., N, N): the matrix of multiplication by b (small bases): row i holds b_j at the target of (i, j)."""
        ext = np.concatenate([bc, np.zeros(bc.shape[:-1] + (1,))], axis=-1)
        return ext[..., self.multab]

    def square(self, a: TM) -> TM:
        return self.mul(a, a)

    def ipow(self, a: TM, n: int) -> TM:
        if n < 1:
            raise ValueError("ipow needs n >= 1")
        result = None
        base = a
        while n:
            if n & 1:
                result = base if result is None else self.mul(result, base)
            n >>= 1
            if n:
                base = self.mul(base, base)
        return result

    # ------------------------------------------------------------------ intrinsics
    def power_table(self, F: TM, upto: int, cache: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coefficients P (..., upto, N), radii pr (..., upto) and sums S = sum |P| of F, F^2, ..., F^upto.

        F^j = F^(j-1) * F as in :meth:`mul`, with the F side prepared once and the bounds of all products
        taken together: ``|F^(j-1)| . Vb`` is the dropped pairs, the rounding ``g_mul sa sb`` and the cross
        term ``sa rb`` of the product, and r_j = |F^(j-1)| . Vb + r_(j-1) (sb + rb) adds ``ra (sb + rb)``.
        ``cache`` (a dict for the same F) keeps the table for a later call with the same or a lower order."""
        hit = None if cache is None else cache.get("table")
        if hit is not None and hit[0].shape[-2] >= upto:
            P, pr, S = hit
            return P[..., :upto, :], pr[..., :upto], S[..., :upto]
        fc = F.coef
        shape = F.rad.shape
        P = np.empty(shape + (upto, self.N))
        P[..., 0, :] = fc
        if upto > 1:
            Fg = self.mulmat(fc) if self.small else fc[..., self.pj]
            FD = np.abs(fc) @ self.D1
            sb, rb = FD[..., -1], F.rad
            Wb = FD[..., :-1] @ self.trunc1.T  # (..., k+2): trunc weights per degree of x, last entry 0
            Wb[..., -1] = self.g_mul * sb + rb
            Vb = Wb @ self.D1.T  # (..., N), non-negative
            x = fc
            for j in range(1, upto):
                if self.small:
                    x = (x[..., None, :] @ Fg)[..., 0, :]
                else:
                    x = np.add.reduceat(x[..., self.pi] * Fg, self.starts, axis=-1)
                P[..., j, :] = x
        aP = np.abs(P)
        S = _sum(aP, -1)
        pr = np.empty(shape + (upto,))
        pr[..., 0] = F.rad
        if upto > 1:
            T = _sum(aP[..., :-1, :] * Vb[..., None, :], -1)  # (..., upto - 1)
            sbrb = sb + rb
            for j in range(1, upto):
                pr[..., j] = T[..., j - 1] + pr[..., j - 1] * sbrb
            pr[..., 1:] = self.up(pr[..., 1:])
        if cache is not None:
            cache["table"] = (P, pr, S)
        return P, pr, S

    def powers(self, F: TM, upto: int, cache: dict | None = None) -> list[TM]:
        """[F, F^2, ..., F^upto] as TMs (see :meth:`power_table`)."""
        P, pr, _ = self.power_table(F, upto, cache)
        return [TM(P[..., j, :], pr[..., j]) for j in range(upto)]

    def _series(self, F: TM, mid: np.ndarray, rad: np.ndarray, lagrange: np.ndarray,
                cache: dict | None = None) -> TM:
        """sum_j (mid_j +- rad_j) F^j for j = 0..k plus a remainder radius ``lagrange``.

        ``mid``/``rad`` have shape (..., k+1); F has no constant term, so neither has any F^j and the
        constant mid_0 is added exactly."""
        k = mid.shape[-1] - 1
        P, pr, S = self.power_table(F, k, cache)
        m1, r1 = mid[..., 1:], rad[..., 1:]
        coef = (m1[..., None, :] @ P)[..., 0, :]
        coef[..., 0] = mid[..., 0]
        am = np.abs(m1)
        # sum_j |m_j| r_j + rho_j (S_j + r_j), the dot product's rounding gamma_{k+1} sum_j |m_j| S_j
        tot = _sum(am * (pr + gamma(k + 1) * S) + r1 * (S + pr), -1) + rad[..., 0]
        return TM(coef, self.up(tot + lagrange))

    def split_const(self, t: TM) -> tuple[np.ndarray, TM]:
        c0 = t.coef[..., 0].copy()
        F = t.coef.copy()
        F[..., 0] = 0.0
        return c0, TM(F, t.rad)

    def _fact_coeffs(self, base: np.ndarray, err: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """base_j / j! (j = 0..k) with error bounds, given base (..., k+1) enclosed by base +- err."""
        fact = self.fact[: k + 1]
        m = base / fact
        r = next_up(next_up(err / fact) + 2.0 * U * np.abs(m))
        return m, r

    def _order(self, q: np.ndarray, scale: np.ndarray | float = 1.0) -> int:
        """The expansion order j <= k at which the next term ~ q^(j+1) * scale drops below SERIES_TOL
        (any order is sound: its own Lagrange remainder is added; this only saves products)."""
        qmax = float(q.max()) if np.size(q) else 0.0
        smax = float(scale) if isinstance(scale, (int, float)) else float(np.max(scale))
        if not (qmax < 1.0) or not (smax > 0):
            return self.k
        if qmax == 0.0:
            return 1
        # smallest j >= 1 with qmax^(j+1) * smax <= SERIES_TOL
        j = math.ceil(math.log(SERIES_TOL / smax) / math.log(qmax)) - 1
        return int(min(max(j, 1), self.k))

    def sin_cos(self, t: TM, which: str, cache: dict | None = None) -> TM:
        """sin or cos of a TM by Taylor expansion at its constant term, Lagrange remainder by intervals.

        ``cache`` (a dict per argument) shares the split, the powers of F and sin/cos(c0) between the sin
        and the cos of the same argument."""
        cache = {} if cache is None else cache
        if "F" not in cache:
            c0, F = self.split_const(t)
            fmag = self.dev_mag(F)  # >= |F| on the domain
            s, c = np.sin(c0), np.cos(c0)
            sc = np.empty(c0.shape + (4,))
            sc[..., 0] = s
            sc[..., 1] = c
            np.negative(sc[..., :2], out=sc[..., 2:])
            esc = np.abs(sc[..., :2]) * LIBM_REL + TINY
            if c0.size and not np.abs(c0).max() <= TRIG_MAX:  # also NaN
                big = ~(np.abs(c0) <= TRIG_MAX)  # do not trust argument reduction there: use [-1, 1]
                sc = np.where(big[..., None], 0.0, sc)
                esc = np.where(big[..., None], 1.0, esc)
            k = self._order(fmag)
            cache.update(F=F, fmag=fmag, k=k, powers={}, sc=sc, esc=esc, small=bool(fmag.size == 0 or fmag.max() < 0.25))
        F, fmag, k = cache["F"], cache["fmag"], cache["k"]
        shift = 0 if which == "sin" else 1
        # derivative i of sin (of cos: i + 1) at c0, cycling sin, cos, -sin, -cos
        idx = self._cycle[shift][: k + 1]
        mid, rad = self._fact_coeffs(cache["sc"][..., idx], cache["esc"][..., idx % 2], k)
        if cache["small"]:
            dk1 = 1.0  # |sin^(j)| <= 1; the refinement below only pays off for wide arguments
        else:
            rng = self.range(t)
            jj = (k + 1) % 4 if which == "sin" else (k + 2) % 4  # cos^(j) = sin^(j+1)
            dk1 = (rng.sin() if jj % 2 == 0 else rng.cos()).mag()  # |sin^(j)| is |sin| or |cos|
        lag = self._lagrange(dk1, fmag, k)
        return self._series(F, mid, rad, lag, cache["powers"])

    def _lagrange(self, dmag: np.ndarray, fmag: np.ndarray, k: int) -> np.ndarray:
        """Upper bound of dmag * fmag^(k+1) / (k+1)!."""
        r = dmag * _pow_up(fmag, k + 1) / math.factorial(k + 1)
        r = r * ops_factor(4) + TINY
        return np.where(r != r, np.inf, r)

    def exp(self, t: TM, cache: dict | None = None) -> TM:
        c0, F = self.split_const(t)
        fmag = self.dev_mag(F)  # >= |F| on the domain
        k = self._order(fmag)
        e = np.exp(c0)
        ee = np.abs(e) * LIBM_REL + TINY
        base = np.repeat(e[..., None], k + 1, axis=-1)
        mid, rad = self._fact_coeffs(base, np.repeat(ee[..., None], k + 1, axis=-1), k)
        dk1 = self.range(t).exp().mag()
        lag = self._lagrange(dk1, fmag, k)
        return self._series(F, mid, rad, lag, None if cache is None else cache.setdefault("exp_powers", {}))

    def reciprocal(self, t: TM) -> tuple[TM, np.ndarray]:
        """1/t and a mask of batch elements whose range contains 0 (their result is meaningless)."""
        rng = self.range(t)
        bad = rng.contains_zero() | ~rng.is_finite()
        c0, F = self.split_const(t)
        c0 = np.where(bad, 1.0, c0)
        F = TM(np.where(bad[..., None], 0.0, F.coef), np.where(bad, 0.0, F.rad))
        fmag = self.dev_mag(F)  # >= |F| on the domain
        safe_mig = np.where(bad, 1.0, rng.mig())
        dmag = next_up(1.0 / safe_mig)
        k = self._order(fmag * dmag)
        # (1/c0)^(j+1) by repeated products of fl(1/c0): relative error <= (1+u)^(2j+2) - 1
        inv = 1.0 / c0
        mags = np.cumprod(np.repeat(inv[..., None], k + 1, axis=-1), axis=-1)
        mid = mags * self.alt_sign[: k + 1]
        rad = np.abs(mags) * self.rec_rel[: k + 1] + TINY
        # remainder (-F)^(k+1) / xi^(k+2) with xi in c0 + [range F] = range(t)
        lag = _pow_up(fmag, k + 1) * _pow_up(dmag, k + 2)
        lag = lag * ops_factor(2) + TINY
        lag = np.where(lag != lag, np.inf, lag)
        return self._series(F, mid, rad, lag), bad

    # ------------------------------------------------------------------ saturation
    def clip(self, t: TM, low: np.ndarray, high: np.ndarray, rng: Interval | None = None) -> TM:
        """A TM enclosing clip(h, low, high) for every h enclosed by t (bounds broadcast over the batch).

        Inside the bounds t is returned; fully saturated elements become the constant bound; partly saturated
        ones get either ``t + [min(0, high - max t), max(0, low - min t)]`` (keeps the dependence on z) or the
        constant hull of the clipped range, whichever is narrower."""
        low = np.asarray(low, dtype=float)
        high = np.asarray(high, dtype=float)
        rng = self.range(t) if rng is None else rng
        inside = (rng.lo >= low) & (rng.hi <= high)
        if inside.all():
            return t
        with np.errstate(invalid="ignore", over="ignore"):
            add_hi = np.maximum(0.0, next_up(low - rng.lo))
            add_lo = np.minimum(0.0, next_down(high - rng.hi))
        # option a: keep t, widen by the clipped amount (as a centred interval)
        ma = add_lo * 0.5 + add_hi * 0.5
        ra = next_up(np.maximum(add_hi - ma, ma - add_lo))
        ta = self.add_const(t, np.where(inside, 0.0, ma), np.where(inside, 0.0, ra))
        wa = next_up(rng.hi - rng.lo) + 2 * ra
        # option b: constant hull of the clipped range
        cl = Interval._raw(np.minimum(np.maximum(rng.lo, low), high), np.minimum(np.maximum(rng.hi, low), high))
        wb = cl.hi - cl.lo
        tb = self.const(cl.mid, cl.rad, t.rad.shape)
        use_b = ~inside & (wb <= wa)
        coef = np.where(inside[..., None], t.coef, np.where(use_b[..., None], tb.coef, ta.coef))
        rad = np.where(inside, t.rad, np.where(use_b, tb.rad, ta.rad))
        return TM(coef, rad)

    # ------------------------------------------------------------------ evaluation (tests, diagnostics)
    def eval_poly(self, coef: np.ndarray, z: np.ndarray) -> np.ndarray:
        """p(z) in floating point for points z of shape (P, n) (not rigorous; for tests and sampling)."""
        mon = np.prod(z[:, None, :] ** self.exponents[None, :, :], axis=-1)  # (P, N)
        return coef @ mon.T



@lru_cache(maxsize=64)
def reference_basis(n: int, k: int, allowance: bool = False) -> ReferenceBasis:
    return ReferenceBasis(n, k, allowance)


# ------------------------------------------------------------------------- the program executors
def run_tm_stacked(prog: Program, B: ReferenceBasis, coef: np.ndarray, rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run a ``linear_head`` program on stacked input TMs ``coef`` (S, n_in, N), ``rad`` (S, n_in).

    Returns output coefficients (S, n_out, N), radii (S, n_out) and the may-vanish-denominator mask (S,)."""
    S = coef.shape[0]
    ins = [TM(coef[:, i], rad[:, i]) for i in range(prog.n_inputs)]
    regs, bad = _run_ops(prog, B, ins, (S,))
    tab = head_tables(prog)
    out = np.matmul(prog.lin_mid, coef)
    abs_in = np.add.reduce(np.abs(coef), -1)  # (S, n_in)
    # gamma |L_m| sum|X| + L_r sum|X| and (|L_m| + L_r) r_X, with the tables rounded up
    err = abs_in @ tab["A_sum"] + rad @ tab["A_rad"]
    out[:, :, 0] += prog.const_mid
    err += tab["const_rad"] + U * np.abs(out[:, :, 0])  # the constant's rounding
    if tab["rest_idx"]:
        ri = tab["rest_idx"]
        rt = [regs[prog.rest[i]] for i in ri]
        for i, t in zip(ri, rt):
            out[:, i] += t.coef
            err[:, i] += t.rad
        err[:, ri] += U * np.add.reduce(np.abs(out[:, ri]), -1)  # one rounding per coefficient of the sums
    return out, B.up(err), bad


# ------------------------------------------------------------------------------------ executors
def run_tm(prog: Program, B: ReferenceBasis, inputs: Sequence[TM], shape: tuple) -> tuple[list[TM], np.ndarray]:
    """Run on batched TMs of batch shape ``shape``. Returns the outputs and a mask where a denominator
    (a reciprocal's argument) may vanish."""
    regs, bad = _run_ops(prog, B, inputs, shape)
    return [regs[o] for o in prog.outputs], bad


def _run_ops(prog: Program, B: ReferenceBasis, inputs: Sequence[TM], shape: tuple) -> tuple[list, np.ndarray]:
    regs: list[TM | None] = [None] * len(prog.ops)
    caches: dict[int, dict] = {}
    bad = np.zeros(shape, dtype=bool)
    for i, op in enumerate(prog.ops):
        c = op.code
        if c == "in":
            v = inputs[op.n]
        elif c == "add":
            v = regs[op.args[0]]
            for a in op.args[1:]:
                v = B.add(v, regs[a])
        elif c == "mul":
            v = regs[op.args[0]]
            for a in op.args[1:]:
                v = B.mul(v, regs[a])
        elif c == "scale":
            v = B.scale(regs[op.args[0]], op.mid, op.rad)
        elif c == "addc":
            v = B.add_const(regs[op.args[0]], op.mid, op.rad)
        elif c == "const":
            v = B.const(op.mid, op.rad, shape)
        elif c == "pow":
            v = B.ipow(regs[op.args[0]], op.n)
        elif c == "recip":
            v, b = B.reciprocal(regs[op.args[0]])
            bad |= b
        elif c in ("sin", "cos"):
            a = op.args[0]
            v = B.sin_cos(regs[a], c, caches.setdefault(a, {}))
        elif c == "exp":
            a = op.args[0]
            v = B.exp(regs[a], caches.setdefault(a, {}))
        else:  # pragma: no cover - compile_program emits only the codes above
            raise ValueError(f"unknown op {c}")
        regs[i] = v
    return regs, bad


def run_interval(prog: Program, inputs: Sequence[Interval]) -> tuple[list[Interval], np.ndarray]:
    """Run on intervals (arrays broadcast). Returns the outputs and a may-vanish-denominator mask."""
    regs: list[Interval | None] = [None] * len(prog.ops)
    shape = np.broadcast_shapes(*[x.shape for x in inputs]) if inputs else ()
    bad = np.zeros(shape, dtype=bool)
    for i, op in enumerate(prog.ops):
        c = op.code
        if c == "in":
            v = inputs[op.n]
        elif c == "add":
            v = regs[op.args[0]]
            for a in op.args[1:]:
                v = v + regs[a]
        elif c == "mul":
            v = regs[op.args[0]]
            for a in op.args[1:]:
                v = v * regs[a]
        elif c == "scale":
            v = regs[op.args[0]] * op.iv
        elif c == "addc":
            v = regs[op.args[0]] + op.iv
        elif c == "const":
            v = Interval(np.broadcast_to(op.iv.lo, shape), np.broadcast_to(op.iv.hi, shape))
        elif c == "pow":
            v = regs[op.args[0]].ipow(op.n)
        elif c == "recip":
            a = regs[op.args[0]]
            bad = bad | a.contains_zero()
            v = a.reciprocal()
        elif c == "sin":
            v = regs[op.args[0]].sin()
        elif c == "cos":
            v = regs[op.args[0]].cos()
        elif c == "exp":
            v = regs[op.args[0]].exp()
        else:  # pragma: no cover
            raise ValueError(f"unknown op {c}")
        regs[i] = v
    return [regs[o] for o in prog.outputs], bad
