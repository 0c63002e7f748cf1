"""Outward-rounded float helpers for the box bounds of :mod:`velm.spec` (numpy, round-to-nearest hardware).

Every ``*_up`` result is >= both the exact real result and the round-to-nearest float result of the same
operation on the same (or smaller) inputs; ``*_down`` symmetrically. This "dominates the float evaluation"
property is what lets :meth:`velm.spec.Spec.box_loss` bound the *computed* point loss as well as the exact one.
NaN bounds are widened to the whole line (a NaN upper bound becomes +inf, a NaN lower bound -inf).
Callers run these under ``np.errstate(all="ignore")`` (overflow and inf - inf are expected and handled).
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

_INF = np.inf
_MAX = float(np.finfo(np.float64).max)


def up(x: np.ndarray) -> np.ndarray:
    """The next float above ``x`` (so that ``up(RN(v)) >= v`` for every real ``v``)."""
    return np.nextafter(x, _INF)


def down(x: np.ndarray) -> np.ndarray:
    return np.nextafter(x, -_INF)


def _finite_overflow(a: np.ndarray, b: np.ndarray, r: np.ndarray, sign: float) -> np.ndarray:
    """Where finite a, b overflowed to ``sign * inf`` against the rounding direction, use the largest double."""
    bad = (r == sign * _INF) & np.isfinite(a) & np.isfinite(b)
    return np.where(bad, sign * _MAX, r)


def nan_to_up(x: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(x), _INF, x)


def nan_to_down(x: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(x), -_INF, x)


def _two_sum_error(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Knuth's TwoSum: the exact rounding error ``(a + b) - s`` (NaN when an operand or ``s`` is infinite)."""
    bb = s - a
    return (a - (s - bb)) + (b - bb)


def add_up(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest float >= a + b when the sum is finite (exact sums stay exact); NaN -> +inf."""
    s = a + b
    err = _two_sum_error(a, b, s)
    return _finite_overflow(a, b, nan_to_up(np.where(err > 0, up(s), s)), -1.0)


def add_down(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    s = a + b
    err = _two_sum_error(a, b, s)
    return _finite_overflow(a, b, nan_to_down(np.where(err < 0, down(s), s)), 1.0)


_SPLIT = 134217729.0  # 2**27 + 1 (Veltkamp)
_SMALL, _BIG, _PBIG = 2.0**-900, 2.0**995, 2.0**1000


def _product_error(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Dekker's TwoProduct: the exact error ``a*b - p``, or NaN where over/underflow could spoil it."""
    ca = _SPLIT * a
    a_hi = ca - (ca - a)
    a_lo = a - a_hi
    cb = _SPLIT * b
    b_hi = cb - (cb - b)
    b_lo = b - b_hi
    err = a_lo * b_lo - (((p - a_hi * b_hi) - a_lo * b_hi) - a_hi * b_lo)
    aa, ab, ap = np.abs(a), np.abs(b), np.abs(p)
    safe = (aa >= _SMALL) & (aa <= _BIG) & (ab >= _SMALL) & (ab <= _BIG) & (ap >= _SMALL) & (ap <= _PBIG)
    return np.where(safe, err, np.nan)


def mul_up(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest float >= a * b in the normal range (exact products stay exact); elsewhere one float above."""
    p = a * b
    err = _product_error(a, b, p)
    exact = (a == 0) | (b == 0) | (np.abs(a) == 1) | (np.abs(b) == 1) | (err == 0)
    keep = exact | (err < 0)
    return _finite_overflow(a, b, nan_to_up(np.where(keep, p, up(p))), -1.0)


def mul_down(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    p = a * b
    err = _product_error(a, b, p)
    exact = (a == 0) | (b == 0) | (np.abs(a) == 1) | (np.abs(b) == 1) | (err == 0)
    keep = exact | (err > 0)
    return _finite_overflow(a, b, nan_to_down(np.where(keep, p, down(p))), 1.0)


def rational_enclosure(value: Fraction) -> tuple[float, float, float]:
    """``(nearest, lo, hi)``: the nearest double of ``value`` and floats ``lo <= value <= hi`` around it.

    Raises OverflowError when ``value`` is beyond the double range.
    """
    nearest = float(value)  # correctly rounded by Python
    if not np.isfinite(nearest):
        raise OverflowError(f"{value} is outside the range of double precision")
    exact = Fraction(nearest)
    if exact == value:
        return nearest, nearest, nearest
    if exact < value:
        return nearest, nearest, float(np.nextafter(nearest, _INF))
    return nearest, float(np.nextafter(nearest, -_INF)), nearest
