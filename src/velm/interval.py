"""Sound, vectorised interval arithmetic over numpy arrays.

numpy computes in round-to-nearest and cannot switch the rounding mode, so every operation here computes
its endpoints in round-to-nearest and then moves them one ulp outward with ``np.nextafter``. IEEE 754
rounds + - * / and sqrt correctly, so the exact real result lies within half an ulp of the computed one
and one step outward encloses it. numpy's transcendental functions (sin, cos, exp, log, tanh) are not
correctly rounded (SIMD paths are documented to a few ulp), so their results are widened by a generous
``_ULPS`` ulps relative margin plus the smallest subnormal; arguments of sin/cos beyond ``TRIG_MAX`` in
magnitude give [-1, 1] instead of trusting the argument reduction.

An ``Interval`` stands for the set of reals between ``lo`` and ``hi`` (infinite endpoints mean unbounded).
Division by an interval containing 0 gives [-inf, inf] (sound: the quotient set is unbounded); use
``contains_zero`` to detect it and report it.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any, Mapping

import numpy as np
import sympy

from velm.errors import ExpressionError
from velm.expr import as_sympy
from velm.rounding import PHASE_SLACK, TRIG_MAX, enclose_rational, next_down, next_up, widen_hi, widen_lo

__all__ = ["Interval", "eval_sympy", "PI", "enclose_rational", "next_down", "next_up"]

_INF = np.inf
_widen_lo = widen_lo
_widen_hi = widen_hi


def _fix_nan(x: np.ndarray, fill: float) -> np.ndarray:
    """0 * inf in an endpoint product means 0 * (an unbounded real) = 0 for the real set."""
    return np.where(np.isnan(x), fill, x)


class Interval:
    """Elementwise intervals ``[lo, hi]`` over numpy arrays of equal (broadcast) shape."""

    __slots__ = ("lo", "hi")
    __array_priority__ = 1000  # make numpy defer to our reflected operators

    def __init__(self, lo: Any, hi: Any | None = None):
        lo = np.asarray(lo, dtype=float)
        hi = lo if hi is None else np.asarray(hi, dtype=float)
        lo, hi = np.broadcast_arrays(lo, hi)
        self.lo = np.array(lo, dtype=float)
        self.hi = np.array(hi, dtype=float)

    # ---------------------------------------------------------------- construction
    @classmethod
    def _raw(cls, lo: np.ndarray, hi: np.ndarray) -> "Interval":
        """Internal: wrap two float arrays of equal shape without copying or checking."""
        obj = object.__new__(cls)
        obj.lo = lo
        obj.hi = hi
        return obj

    @classmethod
    def from_number(cls, x: Any) -> "Interval":
        """A point interval for doubles; ints and Fractions are enclosed exactly (outward if not a double)."""
        if isinstance(x, (int, Fraction)) and not isinstance(x, bool):
            lo, hi = enclose_rational(Fraction(x))
            return cls(lo, hi)
        arr = np.asarray(x, dtype=float)
        return cls(arr, arr)

    @classmethod
    def from_rational(cls, p: int, q: int = 1) -> "Interval":
        """The tightest double interval containing the exact rational p/q."""
        lo, hi = enclose_rational(Fraction(int(p), int(q)))
        return cls(lo, hi)

    @classmethod
    def hull_of(cls, a: "Interval", b: "Interval") -> "Interval":
        return cls(np.minimum(a.lo, b.lo), np.maximum(a.hi, b.hi))

    @classmethod
    def entire(cls, shape: tuple = ()) -> "Interval":
        return cls(np.full(shape, -_INF), np.full(shape, _INF))

    # ---------------------------------------------------------------- basic properties
    @property
    def shape(self) -> tuple:
        return self.lo.shape

    @property
    def mid(self) -> np.ndarray:
        m = self.lo * 0.5 + self.hi * 0.5
        if np.isfinite(m).all():
            return np.minimum(np.maximum(m, self.lo), self.hi)
        m = np.where(np.isfinite(m), m, np.where(np.isfinite(self.lo), self.lo, np.where(np.isfinite(self.hi), self.hi, 0.0)))
        return np.clip(m, self.lo, self.hi)

    @property
    def rad(self) -> np.ndarray:
        """An upper bound of the distance from ``mid`` to either endpoint."""
        m = self.mid
        return np.nextafter(np.maximum(self.hi - m, m - self.lo), _INF)

    @property
    def width(self) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            return next_up(self.hi - self.lo)

    def mag(self) -> np.ndarray:
        """max |x| over the interval."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def mig(self) -> np.ndarray:
        """min |x| over the interval (0 if it contains 0)."""
        return np.where((self.lo <= 0) & (self.hi >= 0), 0.0, np.minimum(np.abs(self.lo), np.abs(self.hi)))

    def contains(self, x: Any) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return (self.lo <= x) & (x <= self.hi)

    def contains_zero(self) -> np.ndarray:
        return (self.lo <= 0) & (self.hi >= 0)

    def is_finite(self) -> np.ndarray:
        return np.isfinite(self.lo) & np.isfinite(self.hi)

    def __getitem__(self, key) -> "Interval":
        return Interval._raw(self.lo[key], self.hi[key])

    def __repr__(self) -> str:
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    # ---------------------------------------------------------------- arithmetic
    @staticmethod
    def _lift(x: Any) -> "Interval":
        if isinstance(x, Interval):
            return x
        return Interval.from_number(x)

    def __neg__(self) -> "Interval":
        return Interval._raw(-self.hi, -self.lo)

    def __pos__(self) -> "Interval":
        return self

    def __add__(self, other: Any) -> "Interval":
        o = other if isinstance(other, Interval) else Interval.from_number(other)
        lo = np.nextafter(self.lo + o.lo, -_INF)
        hi = np.nextafter(self.hi + o.hi, _INF)
        # inf + (-inf) only arises from unbounded operands: the sum is unbounded
        return Interval._raw(np.where(lo != lo, -_INF, lo), np.where(hi != hi, _INF, hi))

    __radd__ = __add__

    def __sub__(self, other: Any) -> "Interval":
        return self + (-self._lift(other))

    def __rsub__(self, other: Any) -> "Interval":
        return self._lift(other) + (-self)

    def __mul__(self, other: Any) -> "Interval":
        o = other if isinstance(other, Interval) else Interval.from_number(other)
        a, b, c, d = self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi
        # fmin/fmax skip the NaN of 0 * inf (that product is 0 for the real set); all four NaN -> 0
        lo = np.fmin(np.fmin(a, b), np.fmin(c, d))
        hi = np.fmax(np.fmax(a, b), np.fmax(c, d))
        lo = np.nextafter(lo, -_INF)
        hi = np.nextafter(hi, _INF)
        return Interval._raw(np.where(lo != lo, 0.0, lo), np.where(hi != hi, 0.0, hi))

    __rmul__ = __mul__

    def reciprocal(self) -> "Interval":
        """1/x; [-inf, inf] where the interval contains 0."""
        zero = self.contains_zero()
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = next_down(1.0 / self.hi)
            hi = next_up(1.0 / self.lo)
        lo = np.where(zero, -_INF, lo)
        hi = np.where(zero, _INF, hi)
        return Interval(lo, hi)

    def __truediv__(self, other: Any) -> "Interval":
        o = self._lift(other)
        zero = o.contains_zero()
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            q = [self.lo / o.lo, self.lo / o.hi, self.hi / o.lo, self.hi / o.hi]
        # inf/inf cannot occur with finite divisors away from 0 unless the numerator is unbounded
        lo = np.minimum(np.minimum(q[0], q[1]), np.minimum(q[2], q[3]))
        hi = np.maximum(np.maximum(q[0], q[1]), np.maximum(q[2], q[3]))
        bad = zero | np.isnan(lo) | np.isnan(hi)
        lo = np.where(bad, -_INF, next_down(lo))
        hi = np.where(bad, _INF, next_up(hi))
        return Interval(lo, hi)

    def __rtruediv__(self, other: Any) -> "Interval":
        return self._lift(other) / self

    def __pow__(self, n: Any) -> "Interval":
        if isinstance(n, (int, np.integer)) and not isinstance(n, bool):
            return self.ipow(int(n))
        raise ExpressionError(f"interval power with a non-integer exponent {n!r} (use sqrt or exp/log)")

    def ipow(self, n: int) -> "Interval":
        """x**n for an integer n (negative n via the reciprocal)."""
        if n == 0:
            return Interval(np.ones(self.shape), np.ones(self.shape))
        if n < 0:
            return self.ipow(-n).reciprocal()
        if n == 1:
            return self
        alo, ahi = np.abs(self.lo), np.abs(self.hi)
        if n % 2 == 0:
            big = np.maximum(alo, ahi)
            small = self.mig()
            return Interval(_pow_down(small, n), _pow_up(big, n))
        # odd: monotone increasing
        lo = np.where(self.lo >= 0, _pow_down(alo, n), -_pow_up(alo, n))
        hi = np.where(self.hi >= 0, _pow_up(ahi, n), -_pow_down(ahi, n))
        return Interval(lo, hi)

    def sqr(self) -> "Interval":
        return self.ipow(2)

    def __abs__(self) -> "Interval":
        return Interval(self.mig(), self.mag())

    def abs(self) -> "Interval":
        return abs(self)

    def sqrt(self) -> "Interval":
        """sqrt over the part of the interval where it is defined (x >= 0); NaN where all of it is negative."""
        with np.errstate(invalid="ignore"):
            lo = np.maximum(next_down(np.sqrt(np.maximum(self.lo, 0.0))), 0.0)
            hi = next_up(np.sqrt(self.hi))
        lo = np.where(self.hi < 0, np.nan, lo)
        return Interval(lo, hi)

    def exp(self) -> "Interval":
        with np.errstate(over="ignore"):
            lo = np.maximum(_widen_lo(np.exp(self.lo)), 0.0)
            hi = _widen_hi(np.exp(self.hi))
        return Interval(lo, hi)

    def log(self) -> "Interval":
        """log over the part where x > 0; NaN where none of it is positive."""
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = np.where(self.lo > 0, _widen_lo(np.log(np.where(self.lo > 0, self.lo, 1.0))), -_INF)
            hi = _widen_hi(np.log(np.where(self.hi > 0, self.hi, 1.0)))
        hi = np.where(self.hi > 0, hi, np.nan)
        return Interval(lo, hi)

    def tanh(self) -> "Interval":
        lo = np.maximum(_widen_lo(np.tanh(self.lo)), -1.0)
        hi = np.minimum(_widen_hi(np.tanh(self.hi)), 1.0)
        return Interval(lo, hi)

    def sin(self) -> "Interval":
        return _trig(self, np.sin, max_phase=1, min_phase=3)

    def cos(self) -> "Interval":
        return _trig(self, np.cos, max_phase=0, min_phase=2)

    def tan(self) -> "Interval":
        return self.sin() / self.cos()

    def minimum(self, other: Any) -> "Interval":
        o = self._lift(other)
        return Interval(np.minimum(self.lo, o.lo), np.minimum(self.hi, o.hi))

    def maximum(self, other: Any) -> "Interval":
        o = self._lift(other)
        return Interval(np.maximum(self.lo, o.lo), np.maximum(self.hi, o.hi))

    def clip(self, low: Any, high: Any) -> "Interval":
        """The image of the interval under x -> min(max(x, low), high) (exact: clip is monotone)."""
        low = np.asarray(low, dtype=float)
        high = np.asarray(high, dtype=float)
        return Interval(np.clip(self.lo, low, high), np.clip(self.hi, low, high))


def _pow_up(x: np.ndarray, n: int) -> np.ndarray:
    """Upper bound of x**n for x >= 0 by square-and-multiply, rounding every product up."""
    result = np.ones_like(x)
    base = x
    with np.errstate(over="ignore", invalid="ignore"):
        while n:
            if n & 1:
                result = next_up(result * base)
            n >>= 1
            if n:
                base = next_up(base * base)
    return _fix_nan(result, 0.0)


def _pow_down(x: np.ndarray, n: int) -> np.ndarray:
    result = np.ones_like(x)
    base = x
    with np.errstate(over="ignore", invalid="ignore"):
        while n:
            if n & 1:
                result = np.maximum(next_down(result * base), 0.0)
            n >>= 1
            if n:
                base = np.maximum(next_down(base * base), 0.0)
    return _fix_nan(result, 0.0)


_TWO_OVER_PI = 2.0 / math.pi  # only used to locate extrema; a generous slack makes the test conservative


def _has_point(lo: np.ndarray, hi: np.ndarray, phase: int) -> np.ndarray:
    """Conservatively: does [lo, hi] contain (phase + 4k) * pi/2 for some integer k? (True when unsure.)"""
    with np.errstate(invalid="ignore", over="ignore"):
        tlo = lo * _TWO_OVER_PI
        thi = hi * _TWO_OVER_PI
        slack_lo = np.abs(tlo) * PHASE_SLACK + PHASE_SLACK
        slack_hi = np.abs(thi) * PHASE_SLACK + PHASE_SLACK
        klo = np.ceil((tlo - slack_lo - phase) / 4.0)
        khi = np.floor((thi + slack_hi - phase) / 4.0)
    return ~(klo > khi)  # NaN -> True (conservative)


def _trig(x: Interval, fn, max_phase: int, min_phase: int) -> Interval:
    lo, hi = x.lo, x.hi
    if lo.shape and np.array_equal(lo, hi) and np.all(np.abs(lo) <= TRIG_MAX):
        v = fn(lo)  # point arguments: no extremum can lie strictly inside
        return Interval._raw(np.maximum(_widen_lo(v), -1.0), np.minimum(_widen_hi(v), 1.0))
    with np.errstate(invalid="ignore"):
        safe_lo = np.where(np.isfinite(lo), lo, 0.0)
        safe_hi = np.where(np.isfinite(hi), hi, 0.0)
        flo, fhi = fn(safe_lo), fn(safe_hi)
    a = np.minimum(flo, fhi)
    b = np.maximum(flo, fhi)
    out_lo = np.maximum(_widen_lo(a), -1.0)
    out_hi = np.minimum(_widen_hi(b), 1.0)
    wide = ~np.isfinite(lo) | ~np.isfinite(hi) | (np.abs(lo) > TRIG_MAX) | (np.abs(hi) > TRIG_MAX)
    wide |= (hi - lo) >= 6.0  # more than ~2pi minus slack: both extrema inside
    out_hi = np.where(wide | _has_point(lo, hi, max_phase), 1.0, out_hi)
    out_lo = np.where(wide | _has_point(lo, hi, min_phase), -1.0, out_lo)
    return Interval(out_lo, out_hi)


# ------------------------------------------------------------------------------------- constants
def _enclose_sympy_number(x: sympy.Expr) -> Interval:
    """A sound enclosure of a sympy number: exact for Rationals/Floats, 80 digits plus margin otherwise."""
    if isinstance(x, sympy.Rational):
        return Interval.from_rational(int(x.p), int(x.q))
    if isinstance(x, sympy.Float):
        r = sympy.Rational(x)  # the exact binary value of the Float
        return Interval.from_rational(int(r.p), int(r.q))
    value = sympy.N(x, 80)
    if not value.is_real or not value.is_finite:
        raise ExpressionError(f"constant {x} is not a finite real number")
    r = sympy.Rational(value)
    lo, hi = enclose_rational(Fraction(int(r.p), int(r.q)))
    # 80 significant digits are far below one ulp: one more ulp outward on each side covers them
    return Interval(next_down(lo), next_up(hi))


PI = _enclose_sympy_number(sympy.pi)


# ------------------------------------------------------------------------------------- tree walk
def eval_sympy(expr: sympy.Expr, env: Mapping[sympy.Symbol, Interval]) -> Interval:
    """Sound interval enclosure of a sympy expression over the velm.expr grammar.

    ``env`` maps each free symbol to an ``Interval`` (arrays broadcast). Piecewise (``where``) gives the hull
    of its branches; Min/Max, abs, sqrt, exp, log, tanh, tan, sin, cos and integer/half-integer powers are
    supported. Unsupported nodes raise ``ExpressionError``.
    """
    memo: dict[sympy.Basic, Interval] = {}
    env = {s: (v if isinstance(v, Interval) else Interval.from_number(v)) for s, v in env.items()}

    def walk(e: sympy.Basic) -> Interval:
        hit = memo.get(e)
        if hit is not None:
            return hit
        out = _node(e)
        memo[e] = out
        return out

    def _node(e: sympy.Basic) -> Interval:
        if e.is_Symbol:
            if e in env:
                return env[e]
            for s, v in env.items():  # tolerate a plain Symbol with the same name
                if s.name == e.name:
                    return v
            raise ExpressionError(f"no interval given for the variable {e}")
        if e.is_Number or isinstance(e, sympy.NumberSymbol):
            return _enclose_sympy_number(e)
        if e.is_Add:
            acc = walk(e.args[0])
            for a in e.args[1:]:
                acc = acc + walk(a)
            return acc
        if e.is_Mul:
            acc = walk(e.args[0])
            for a in e.args[1:]:
                acc = acc * walk(a)
            return acc
        if e.is_Pow:
            base, ex = e.args
            if ex.is_Integer:
                return walk(base).ipow(int(ex))
            if ex.is_Rational and ex.q == 2:
                root = walk(base).sqrt()
                return root.ipow(int(ex.p))
            if ex.is_number or ex.free_symbols:
                b = walk(base)
                return (walk(ex) * b.log()).exp()
        fn = {sympy.sin: Interval.sin, sympy.cos: Interval.cos, sympy.tan: Interval.tan,
              sympy.exp: Interval.exp, sympy.log: Interval.log, sympy.tanh: Interval.tanh,
              sympy.Abs: Interval.abs}.get(e.func)
        if fn is not None and len(e.args) == 1:
            return fn(walk(e.args[0]))
        if e.func in (sympy.Min, sympy.Max):
            acc = walk(e.args[0])
            for a in e.args[1:]:
                acc = acc.minimum(walk(a)) if e.func is sympy.Min else acc.maximum(walk(a))
            return acc
        if isinstance(e, sympy.Piecewise):
            vals = [walk(branch) for branch, _cond in e.args]
            acc = vals[0]
            for v in vals[1:]:
                acc = Interval.hull_of(acc, v)
            return acc
        raise ExpressionError(f"interval evaluation does not support {e.func.__name__} in {e}")

    return walk(as_sympy(expr))
