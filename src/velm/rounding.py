"""The sound core: every floating-point rounding assumption of velm, written once.

All of velm's enclosures (intervals, Taylor models and their compiled kernels, the shield's point
enclosure, the formulas' box bounds, the changes of coordinates) run in IEEE-754 binary64 with
round-to-nearest and make their results sound with the constants and helpers of this module. No other
module writes a rounding constant as a literal (``tests/test_rounding_core.py`` greps for them).

The assumptions (docs/soundness.md §2):

1. ``+ - * /`` and ``sqrt`` are correctly rounded: the exact result lies within half an ulp, so
   ``next_up``/``next_down`` of a computed endpoint is a directed-rounding bound, and a sum or dot product of
   m terms computed in any order is within ``gamma(m) * sum |terms|`` of the exact one (Higham, Thm. 3.1;
   a fused multiply-add only rounds less).
2. ``sin``, ``cos``, ``exp``, ``log``, ``tanh`` and ``x**n`` of the C library and of numpy (including SIMD
   paths) are within ``LIBM_ULPS`` ulps of the exact value for arguments of magnitude <= ``TRIG_MAX``
   (glibc documents <= 1 ulp; 16 leaves a wide margin); beyond ``TRIG_MAX`` sin/cos are bounded by [-1, 1].
3. Underflow: every absolute error is covered by ``TINY`` per operation (16 ulps of a subnormal).
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import numpy as np

__all__ = [
    "U", "ULP", "ETA", "ETA_FLOOR", "TINY", "LIBM_ULPS", "LIBM_REL", "POW_REL", "TRIG_MAX", "GAMMA_SLACK",
    "FLOAT_MAX", "PHASE_SLACK", "gamma", "up_factor", "ops_factor", "next_up", "next_down", "up", "down",
    "widen_lo", "widen_hi", "libm_lo", "libm_hi", "pow_up", "enclose_rational",
]

#: unit roundoff of binary64 round-to-nearest: |fl(x op y) - (x op y)| <= U |x op y|
U = 2.0**-53
#: one ulp of 1.0 (the spacing of doubles in [1, 2)): 2 U
ULP = 2.0 * U
#: the smallest positive subnormal double
ETA = 2.0**-1074
#: additive floor of an upper-bound chain: far above chain * ETA for any chain used here, and a normal
#: number (arithmetic on subnormals is ~100x slower in hardware)
ETA_FLOOR = 2.0**-900
#: absolute margin of one libm result: covers 16 ulps of a subnormal result
TINY = 2.0**-1060
#: assumption 2: libm's and numpy's transcendental functions and powers within this many ulps
LIBM_ULPS = 16.0
#: relative margin of one libm result
LIBM_REL = LIBM_ULPS * ULP
#: relative margin of numpy's ``x**n`` for non-negative x (16 ulps plus slack for the repeated squaring)
POW_REL = 1.0 + 40.0 * ULP
#: sin/cos arguments beyond this magnitude are not trusted to libm's argument reduction: [-1, 1] is used
TRIG_MAX = 2.0**20
#: relative slack on every gamma(m) so that its own computation in floating point rounds upward
GAMMA_SLACK = 2.0**-40
#: relative and absolute slack of the test "does [lo, hi] contain an extremum (phase + 4k) pi/2 of sin/cos"
#: (the arguments are multiplied by a rounded 2/pi): errs towards "contains", which gives the bound +-1
PHASE_SLACK = 1e-12
#: the largest finite double
FLOAT_MAX = float(np.finfo(np.float64).max)


def gamma(m: int) -> float:
    """An upper bound of gamma_m = m U / (1 - m U): the relative error of a sum or dot product of m terms."""
    if m < 0:
        raise ValueError(f"gamma needs m >= 0, got {m}")
    g = m * U / (1.0 - m * U)
    return g * (1.0 + GAMMA_SLACK)


def up_factor(chain: int) -> float:
    """The factor ``1 + 2 gamma(chain)`` that turns a round-to-nearest chain of at most ``chain`` operations
    on non-negative numbers into an upper bound (each operation at most (1 + U), compounded)."""
    return 1.0 + 2.0 * gamma(chain)


def ops_factor(ops: int) -> float:
    """The factor ``1 + 2 ops U`` >= (1 + U)^ops (for ops U <= 1/2): a product or quotient of positive numbers
    computed with ``ops`` roundings, multiplied by it, is an upper bound of the exact one."""
    return 1.0 + 2.0 * ops * U


def next_up(x: Any) -> np.ndarray:
    """The next double above each element (a bound above any real within half an ulp below it)."""
    return np.nextafter(np.asarray(x, dtype=float), np.inf)


def next_down(x: Any) -> np.ndarray:
    """The next double below each element."""
    return np.nextafter(np.asarray(x, dtype=float), -np.inf)


def up(x: float) -> float:
    """Scalar :func:`next_up` (pure Python)."""
    return math.nextafter(x, math.inf)


def down(x: float) -> float:
    """Scalar :func:`next_down` (pure Python)."""
    return math.nextafter(x, -math.inf)


def widen_lo(v: np.ndarray) -> np.ndarray:
    """A lower bound of the exact value of a libm result ``v`` (assumption 2)."""
    return next_down(v - np.abs(v) * LIBM_REL - TINY)


def widen_hi(v: np.ndarray) -> np.ndarray:
    """An upper bound of the exact value of a libm result ``v`` (assumption 2)."""
    return next_up(v + np.abs(v) * LIBM_REL + TINY)


def libm_lo(v: float) -> float:
    """Scalar :func:`widen_lo`."""
    return down(v - (abs(v) * LIBM_REL + TINY)) if math.isfinite(v) else v


def libm_hi(v: float) -> float:
    """Scalar :func:`widen_hi`."""
    return up(v + (abs(v) * LIBM_REL + TINY)) if math.isfinite(v) else v


def pow_up(x: np.ndarray, n: int) -> np.ndarray:
    """Upper bound of x**n for x >= 0 (numpy power, widened; inf stays inf)."""
    return x**n * POW_REL + TINY


def enclose_rational(value: Fraction) -> tuple[float, float]:
    """The tightest pair of doubles lo <= value <= hi (exact rationals, including huge ones)."""
    try:
        f = value.numerator / value.denominator  # correctly rounded
    except OverflowError:
        return (-math.inf, -FLOAT_MAX) if value < 0 else (FLOAT_MAX, math.inf)
    if math.isinf(f):
        return (-math.inf, -FLOAT_MAX) if value < 0 else (FLOAT_MAX, math.inf)
    exact = Fraction(f)
    if exact == value:
        return f, f
    if exact < value:
        return f, up(f)
    return down(f), f


# ------------------------------------------------------------------------------------------------------------
# Tightest directed rounding of + and * (error-free transformations), for the box bounds of velm.spec.
#
# ``add_up(a, b)`` is the smallest double >= a + b, and ``mul_up`` the smallest double >= a * b where TwoProduct
# is exact (elsewhere the double above the nearest, assumption 1); both are also >= the round-to-nearest result of
# the same operation, so a bound built from them dominates the exact and the computed value alike. NaN bounds
# widen to the whole line. Callers run them under ``np.errstate(all="ignore")``.

__all__ += ["VELTKAMP_SPLIT", "TWO_PRODUCT_MIN", "TWO_PRODUCT_MAX_FACTOR", "TWO_PRODUCT_MAX_PRODUCT", "nan_to_up",
            "nan_to_down", "add_up", "add_down", "mul_up", "mul_down"]

#: Veltkamp's splitter 2^27 + 1 for binary64 (53 = 2 * 27 - 1 significand bits)
VELTKAMP_SPLIT = 134217729.0
#: TwoProduct is exact for |a|, |b|, |a b| >= TWO_PRODUCT_MIN: every partial product, down to |a b| 2^-106,
#: is then a normal number
TWO_PRODUCT_MIN = 2.0**-900
#: TwoProduct is exact for |a|, |b| <= TWO_PRODUCT_MAX_FACTOR (the split ``VELTKAMP_SPLIT * a`` stays finite)
TWO_PRODUCT_MAX_FACTOR = 2.0**995
#: ... and for |a b| <= TWO_PRODUCT_MAX_PRODUCT (the partial products stay finite)
TWO_PRODUCT_MAX_PRODUCT = 2.0**1000


def nan_to_up(x: np.ndarray) -> np.ndarray:
    """A NaN upper bound becomes +inf."""
    return np.where(np.isnan(x), math.inf, x)


def nan_to_down(x: np.ndarray) -> np.ndarray:
    """A NaN lower bound becomes -inf."""
    return np.where(np.isnan(x), -math.inf, x)


def _finite_overflow(a: np.ndarray, b: np.ndarray, r: np.ndarray, sign: float) -> np.ndarray:
    """Where finite a, b rounded to ``sign * inf`` against the rounding direction, use the largest double."""
    bad = (r == sign * math.inf) & np.isfinite(a) & np.isfinite(b)
    return np.where(bad, sign * FLOAT_MAX, r)


def _two_sum_error(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Knuth's TwoSum: the exact rounding error ``(a + b) - s`` (NaN when an operand or ``s`` is infinite)."""
    bb = s - a
    return (a - (s - bb)) + (b - bb)


def _two_product_error(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Dekker's TwoProduct: the exact error ``a*b - p``, or NaN outside the range where it is exact."""
    ca = VELTKAMP_SPLIT * a
    a_hi = ca - (ca - a)
    a_lo = a - a_hi
    cb = VELTKAMP_SPLIT * b
    b_hi = cb - (cb - b)
    b_lo = b - b_hi
    err = a_lo * b_lo - (((p - a_hi * b_hi) - a_lo * b_hi) - a_hi * b_lo)
    aa, ab, ap = np.abs(a), np.abs(b), np.abs(p)
    safe = ((aa >= TWO_PRODUCT_MIN) & (aa <= TWO_PRODUCT_MAX_FACTOR) & (ab >= TWO_PRODUCT_MIN)
            & (ab <= TWO_PRODUCT_MAX_FACTOR) & (ap >= TWO_PRODUCT_MIN) & (ap <= TWO_PRODUCT_MAX_PRODUCT))
    return np.where(safe, err, np.nan)


def add_up(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest double >= a + b when the sum is finite (exact sums stay exact); NaN -> +inf."""
    s = a + b
    err = _two_sum_error(a, b, s)
    return _finite_overflow(a, b, nan_to_up(np.where(err > 0, next_up(s), s)), -1.0)


def add_down(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Largest double <= a + b when the sum is finite (exact sums stay exact); NaN -> -inf."""
    s = a + b
    err = _two_sum_error(a, b, s)
    return _finite_overflow(a, b, nan_to_down(np.where(err < 0, next_down(s), s)), 1.0)


def _exact_product(a: np.ndarray, b: np.ndarray, err: np.ndarray) -> np.ndarray:
    return (a == 0) | (b == 0) | (np.abs(a) == 1) | (np.abs(b) == 1) | (err == 0)


def mul_up(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest double >= a * b where TwoProduct is exact (exact products stay exact); elsewhere the double
    above the nearest; NaN -> +inf."""
    p = a * b
    err = _two_product_error(a, b, p)
    keep = _exact_product(a, b, err) | (err < 0)
    return _finite_overflow(a, b, nan_to_up(np.where(keep, p, next_up(p))), -1.0)


def mul_down(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Largest double <= a * b where TwoProduct is exact; elsewhere the double below the nearest; NaN -> -inf."""
    p = a * b
    err = _two_product_error(a, b, p)
    keep = _exact_product(a, b, err) | (err > 0)
    return _finite_overflow(a, b, nan_to_down(np.where(keep, p, next_down(p))), 1.0)
