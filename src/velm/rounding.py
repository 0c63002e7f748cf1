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
