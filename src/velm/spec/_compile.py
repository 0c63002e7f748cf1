"""Compile an atom's function g once into vectorised numpy evaluators: a point evaluator and a box bound.

Both evaluators run the *same* sequence of operations, the point one in round-to-nearest doubles and the
box one in interval arithmetic with the tightest directed rounding of :mod:`velm.rounding` (``add_up``,
``mul_up`` ...: each bound is >= both the exact result and the round-to-nearest one). By induction over that
sequence the interval of every intermediate contains both its exact real value (for any real state in the box, with the
exact rational constants) and its computed double value (for any double state in the box). So the box upper
bound dominates the exact g and the g that :meth:`Spec.holds` / :meth:`Spec.loss` compute.

Linear g = c·s + k is evaluated as ``((c_0 s_0 + c_1 s_1) + ...) + k`` over the non-zero coefficients,
left to right. Polynomial g is evaluated along its sympy tree (sums and products left to right, integer
powers by repeated multiplication). Callers run the evaluators under ``np.errstate(all="ignore")``.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Callable, Sequence

import numpy as np
import sympy

from velm.rounding import (add_down, add_up, enclose_rational, mul_down, mul_up, nan_to_down, nan_to_up,
                           next_up)

PointFn = Callable[[np.ndarray], np.ndarray]
BoxFn = Callable[[np.ndarray, np.ndarray], "tuple[np.ndarray, np.ndarray]"]


def _fraction(r: sympy.Rational) -> Fraction:
    return Fraction(int(r.p), int(r.q))


def _constant(value: Fraction) -> tuple[float, float, float]:
    """``(nearest, lo, hi)``: the nearest double of ``value`` (what the point evaluator uses) and the tightest
    doubles ``lo <= value <= hi``. Raises OverflowError when ``value`` is beyond the double range."""
    nearest = float(value)  # correctly rounded; raises OverflowError when it would round to infinity
    lo, hi = enclose_rational(value)
    return nearest, lo, hi


# ------------------------------------------------------------------------------------------- linear
def compile_linear(coeffs: Sequence[Fraction], const: Fraction) -> tuple[PointFn, Callable[[np.ndarray, np.ndarray], np.ndarray]]:
    """Point evaluator and box *upper bound* of g(s) = coeffs·s + const (exact rationals in)."""
    terms = []  # (index, nearest, lo, hi)
    for i, c in enumerate(coeffs):
        if c != 0:
            terms.append((i, *_constant(c)))
    k_near, _k_lo, k_hi = _constant(const)

    def point(S: np.ndarray) -> np.ndarray:
        g = None
        for i, c, _lo, _hi in terms:
            t = S[..., i] * c
            g = t if g is None else g + t
        if g is None:
            return np.full(S.shape[:-1], k_near)
        return g + k_near if k_near != 0 else g

    def upper(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        u = None
        for i, c, c_lo, c_hi in terms:
            if c_lo == c_hi:  # exactly representable coefficient
                if c == 1.0:
                    t = hi[..., i]
                elif c == -1.0:
                    t = -lo[..., i]
                elif c > 0:
                    t = mul_up(hi[..., i], c)
                else:
                    t = mul_up(lo[..., i], c)
            else:
                cands = [lo[..., i] * c_lo, lo[..., i] * c_hi, hi[..., i] * c_lo, hi[..., i] * c_hi]
                t = nan_to_up(next_up(np.maximum.reduce(cands)))
            t = nan_to_up(t)
            u = t if u is None else add_up(u, t)
        if u is None:
            return np.full(np.broadcast_shapes(lo.shape, hi.shape)[:-1], k_hi)
        return add_up(u, np.float64(k_hi)) if k_hi != 0 else u

    return point, upper


# --------------------------------------------------------------------------------------- polynomial
def _interval_mul(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    (al, ah), (bl, bh) = a, b
    pairs = ((al, bl), (al, bh), (ah, bl), (ah, bh))
    lo = np.minimum.reduce([mul_down(x, y) for x, y in pairs])
    hi = np.maximum.reduce([mul_up(x, y) for x, y in pairs])
    return lo, hi


def _chain(m: np.ndarray, k: int, step: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    p = m
    for _ in range(k - 1):
        p = step(p, m)
    return p


def _interval_pow(a: tuple[np.ndarray, np.ndarray], k: int) -> tuple[np.ndarray, np.ndarray]:
    """Enclosure of the repeated-multiplication power ``b*b*...*b`` (k factors) for b in [lo, hi]."""
    lo, hi = a
    alo, ahi = np.abs(lo), np.abs(hi)
    if k % 2 == 0:
        upper = _chain(np.maximum(alo, ahi), k, mul_up)
        inner = np.where(lo > 0, alo, np.where(hi < 0, ahi, 0.0))
        lower = np.maximum(_chain(inner, k, mul_down), 0.0)
        return nan_to_down(lower), nan_to_up(upper)
    upper = np.where(hi >= 0, _chain(ahi, k, mul_up), -_chain(ahi, k, mul_down))
    lower = np.where(lo >= 0, _chain(alo, k, mul_down), -_chain(alo, k, mul_up))
    return nan_to_down(lower), nan_to_up(upper)


def compile_poly(expr: sympy.Expr, index: dict[sympy.Symbol, int]) -> tuple[PointFn, BoxFn]:
    """Point evaluator and box enclosure ``(lower, upper)`` of a polynomial sympy expression."""
    if expr.is_Symbol:
        i = index[expr]
        return (lambda S: S[..., i]), (lambda lo, hi: (lo[..., i], hi[..., i]))
    if expr.is_Rational:
        near, c_lo, c_hi = _constant(_fraction(expr))
        return (lambda S: np.float64(near)), (lambda lo, hi: (np.float64(c_lo), np.float64(c_hi)))
    if expr.is_Add or expr.is_Mul:
        parts = [compile_poly(a, index) for a in expr.args]
        is_add = expr.is_Add
        neg_one = expr.is_Mul and expr.args[0] == -1  # sympy writes -e as Mul(-1, e): negate exactly
        if neg_one:
            parts = parts[1:]

        def point(S: np.ndarray) -> np.ndarray:
            v = parts[0][0](S)
            for p, _ in parts[1:]:
                v = v + p(S) if is_add else v * p(S)
            return -v if neg_one else v

        def box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            v = parts[0][1](lo, hi)
            for _, b in parts[1:]:
                w = b(lo, hi)
                v = (add_down(v[0], w[0]), add_up(v[1], w[1])) if is_add else _interval_mul(v, w)
            return (-v[1], -v[0]) if neg_one else v

        return point, box
    if expr.is_Pow and expr.exp.is_Integer and int(expr.exp) >= 1:
        k = int(expr.exp)
        base_point, base_box = compile_poly(expr.base, index)

        def point(S: np.ndarray) -> np.ndarray:
            b = base_point(S)
            v = b
            for _ in range(k - 1):
                v = v * b
            return v

        return point, (lambda lo, hi: _interval_pow(base_box(lo, hi), k))
    raise TypeError(f"internal error: {expr!r} is not a polynomial node")  # the parser only builds polynomials
