"""Interval and first-order slope arithmetic over arb (python-flint), for the certificate checker.

An :class:`Iv` is a closed interval [lo, hi] whose endpoints are *exact* arb numbers (radius 0). Every
operation computes an arb ball that contains the exact result and keeps its lower and upper bound, so each
result encloses the exact one (outward rounding at ``flint.ctx.prec`` bits). Endpoints never carry the
30-bit radius of a ball: the intervals are as tight as the working precision.

A :class:`Slope` is the natural interval enclosure ``v`` of an expression over a box Z, an enclosure ``c`` of
its value at a point c of Z, and interval slopes ``s`` with u(z) - u(c) in sum_j s_j (z_j - c_j) for every z
in Z (``s`` is ``0`` for a constant and ``None`` where no slope is known). The rules: sums add slopes; for
u*w, u(z)w(z) - u(c)w(c) = u(z)(w(z) - w(c)) + w(c)(u(z) - u(c)); for a differentiable g, the mean value
theorem on the scalar segment between u(c) and u(z) (both in v) gives the slope g'(v) s_u; |.|, min and max
are 1-Lipschitz with a secant slope in [-1, 1] (resp. in the hull of the two arguments' slopes).
"""

from __future__ import annotations

from fractions import Fraction

from flint import arb, fmpq

__all__ = ["Iv", "Slope", "NotBounded", "exact", "iv_of_fraction", "iv_point", "iv_pi", "iv_e"]


class NotBounded(ArithmeticError):
    """An operation has no finite enclosure on its arguments (division by an interval containing 0, ...)."""


def exact(x: float | Fraction | arb) -> arb:
    """An exact arb of a double (53 bits fit the working precision); a ValueError for any inexact value."""
    a = arb(x)
    if not a.is_exact():
        raise ValueError(f"{x!r} is not exact at the working precision")
    return a


class Iv:
    __slots__ = ("lo", "hi")

    def __init__(self, lo: arb, hi: arb):
        self.lo, self.hi = lo, hi

    def __repr__(self) -> str:
        return f"[{self.lo.str(20, radius=False)}, {self.hi.str(20, radius=False)}]"

    def __add__(self, o: "Iv") -> "Iv":
        return Iv((self.lo + o.lo).lower(), (self.hi + o.hi).upper())

    def __sub__(self, o: "Iv") -> "Iv":
        return Iv((self.lo - o.hi).lower(), (self.hi - o.lo).upper())

    def __neg__(self) -> "Iv":
        return Iv(-self.hi, -self.lo)

    def __mul__(self, o: "Iv") -> "Iv":
        p = (self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi)
        return Iv(min(x.lower() for x in p), max(x.upper() for x in p))

    def recip(self) -> "Iv":
        if not (self.lo > 0 or self.hi < 0):
            raise NotBounded(f"division by an interval containing 0: {self}")
        return Iv((1 / self.hi).lower(), (1 / self.lo).upper())

    def __truediv__(self, o: "Iv") -> "Iv":
        return self * o.recip()

    def power(self, k: int) -> "Iv":
        """self**k for an integer k."""
        if k < 0:
            return self.recip().power(-k)
        if k == 0:
            return ONE
        if k % 2 == 1 or self.lo >= 0:
            return Iv((self.lo ** k).lower(), (self.hi ** k).upper())
        if self.hi <= 0:
            return Iv((self.hi ** k).lower(), (self.lo ** k).upper())
        return Iv(ZERO_A, max(((-self.lo) ** k).upper(), (self.hi ** k).upper()))

    def rpower(self, q: Fraction) -> "Iv":
        """self**q for a non-integer rational q (base must be positive: x**q = exp(q log x))."""
        if not self.lo > 0:
            raise NotBounded(f"a non-integer power of an interval that is not positive: {self}")
        e = arb(fmpq(q.numerator, q.denominator))
        a, b = self.lo ** e, self.hi ** e
        return Iv(a.lower(), b.upper()) if q > 0 else Iv(b.lower(), a.upper())

    def absolute(self) -> "Iv":
        if self.lo >= 0:
            return self
        if self.hi <= 0:
            return -self
        return Iv(ZERO_A, max(-self.lo, self.hi))

    def ball(self) -> arb:
        """An arb ball containing the interval (wider by the 30-bit precision of its radius)."""
        return self.lo.union(self.hi)

    def hull(self, o: "Iv") -> "Iv":
        return Iv(min(self.lo, o.lo), max(self.hi, o.hi))

    def meet(self, o: "Iv") -> "Iv":
        return Iv(max(self.lo, o.lo), min(self.hi, o.hi))

    def inside(self, o: "Iv") -> bool:
        return bool(self.lo >= o.lo and self.hi <= o.hi)


ZERO_A = arb(0)
ONE = Iv(arb(1), arb(1))
ZERO = Iv(ZERO_A, ZERO_A)
UNIT = Iv(arb(-1), arb(1))    # the secant slopes of a 1-Lipschitz function


def iv_of_fraction(q: Fraction) -> Iv:
    b = arb(fmpq(q.numerator, q.denominator))
    return Iv(b.lower(), b.upper())


def iv_point(x: arb) -> Iv:
    return Iv(x, x)


def iv_pi() -> Iv:
    p = arb.pi()
    return Iv(p.lower(), p.upper())


def iv_e() -> Iv:
    e = arb.const_e()
    return Iv(e.lower(), e.upper())


def _monotone(f, x: Iv, increasing: bool) -> Iv:
    a, b = f(x.lo), f(x.hi)
    return Iv(a.lower(), b.upper()) if increasing else Iv(b.lower(), a.upper())


def _by_derivative_sign(f, df, x: Iv) -> Iv:
    """f on x: from its endpoints where the derivative has one sign on x, else from the ball."""
    d = df(x.ball())
    if d > 0 or d < 0:
        return _monotone(f, x, bool(d > 0))
    r = f(x.ball())
    return Iv(r.lower(), r.upper())


def _tan(x: Iv) -> Iv:
    if not (x.ball().cos() > 0 or x.ball().cos() < 0):
        raise NotBounded(f"tan on an interval that may contain a pole: {x}")
    return _monotone(arb.tan, x, True)


def _log(x: Iv) -> Iv:
    if not x.lo > 0:
        raise NotBounded(f"log of an interval that is not positive: {x}")
    return _monotone(arb.log, x, True)


def _sqrt(x: Iv) -> Iv:
    if not x.lo >= 0:
        raise NotBounded(f"sqrt of an interval that is not non-negative: {x}")
    return _monotone(arb.sqrt, x, True)


#: each function on intervals, and its derivative on intervals (None: no slope is used)
FUNCTIONS = {
    "sin": (lambda x: _by_derivative_sign(arb.sin, arb.cos, x), lambda x: FUNCTIONS["cos"][0](x)),
    "cos": (lambda x: _by_derivative_sign(arb.cos, lambda b: -b.sin(), x), lambda x: -FUNCTIONS["sin"][0](x)),
    "tan": (_tan, lambda x: ONE + _tan(x).power(2)),
    "exp": (lambda x: _monotone(arb.exp, x, True), lambda x: _monotone(arb.exp, x, True)),
    "log": (_log, lambda x: x.recip()),
    "sqrt": (_sqrt, lambda x: (Iv(arb(2), arb(2)) * _sqrt(x)).recip() if x.lo > 0 else None),
    "tanh": (lambda x: _monotone(arb.tanh, x, True),
             lambda x: ONE - _monotone(arb.tanh, x, True).power(2)),
}


class Slope:
    __slots__ = ("v", "c", "s")

    def __init__(self, v: Iv, c: Iv, s):
        self.v, self.c, self.s = v, c, s

    @classmethod
    def const(cls, x: Iv) -> "Slope":
        return cls(x, x, 0)

    def __add__(self, o: "Slope") -> "Slope":
        return Slope(self.v + o.v, self.c + o.c, _sadd(self.s, o.s))

    def __neg__(self) -> "Slope":
        return Slope(-self.v, -self.c, _sscale(Iv(arb(-1), arb(-1)), self.s))

    def __sub__(self, o: "Slope") -> "Slope":
        return self + (-o)

    def __mul__(self, o: "Slope") -> "Slope":
        if self.s == 0:
            s = _sscale(self.v, o.s)
        elif o.s == 0:
            s = _sscale(o.v, self.s)
        elif self.s is None or o.s is None:
            s = None
        else:
            s = tuple(self.v * sw + o.c * su for su, sw in zip(self.s, o.s))
        return Slope(self.v * o.v, self.c * o.c, s)

    def recip(self) -> "Slope":
        # 1/w(z) - 1/w(c) = -(w(z) - w(c)) / (w(z) w(c))
        return Slope(self.v.recip(), self.c.recip(), _sscale(-(self.v * self.c).recip(), self.s))

    def __truediv__(self, o: "Slope") -> "Slope":
        return self * o.recip()

    def power(self, k: int) -> "Slope":
        return Slope(self.v.power(k), self.c.power(k),
                     _sscale(Iv(arb(k), arb(k)) * self.v.power(k - 1), self.s) if k else 0)

    def rpower(self, q: Fraction) -> "Slope":
        d = iv_of_fraction(q) * self.v.rpower(q - 1)
        return Slope(self.v.rpower(q), self.c.rpower(q), _sscale(d, self.s))

    def apply(self, name: str) -> "Slope":
        f, df = FUNCTIONS[name]
        d = df(self.v) if self.s not in (0, None) else None
        s = self.s if self.s in (0, None) else (_sscale(d, self.s) if d is not None else None)
        return Slope(f(self.v), f(self.c), s)

    def absolute(self) -> "Slope":
        sign = ONE if self.v.lo >= 0 else (-ONE if self.v.hi <= 0 else UNIT)
        return Slope(self.v.absolute(), self.c.absolute(), _sscale(sign, self.s))

    def maximum(self, o: "Slope") -> "Slope":
        if self.v.lo >= o.v.hi:
            return self
        if o.v.lo >= self.v.hi:
            return o
        return Slope(Iv(max(self.v.lo, o.v.lo), max(self.v.hi, o.v.hi)),
                     Iv(max(self.c.lo, o.c.lo), max(self.c.hi, o.c.hi)), _shull(self.s, o.s))

    def minimum(self, o: "Slope") -> "Slope":
        return -((-self).maximum(-o))

    def either(self, o: "Slope") -> "Slope":
        """The value is one of the two (an undecided condition): no slope."""
        return Slope(self.v.hull(o.v), self.c.hull(o.c), None)

    def excess_weights(self, Z: list[Iv]) -> list[float] | None:
        """Per side j, width(s_j) * width(Z_j): what side j adds to the centred form's width beyond the
        linear part (None without slopes). Only guides the bisection."""
        if self.s is None or self.s == 0:
            return None
        return [float((sj.hi - sj.lo) * (zj.hi - zj.lo)) for sj, zj in zip(self.s, Z)]

    def enclosure(self, Z: list[Iv], centre: list[arb]) -> Iv:
        """The natural enclosure intersected with the centred form c + sum_j s_j (Z_j - c_j)."""
        if self.s is None:
            return self.v
        if self.s == 0:
            return self.v.meet(self.c)
        out = self.c
        for sj, zj, cj in zip(self.s, Z, centre):
            out = out + sj * (zj - Iv(cj, cj))
        return self.v.meet(out)


def _sadd(a, b):
    if a == 0:
        return b
    if b == 0:
        return a
    if a is None or b is None:
        return None
    return tuple(x + y for x, y in zip(a, b))


def _sscale(k: Iv, s):
    if s == 0 or s is None:
        return s
    return tuple(k * x for x in s)


def _shull(a, b):
    if a is None or b is None:
        return None
    if a == 0 and b == 0:
        return 0
    n = len(a) if a != 0 else len(b)
    a = a if a != 0 else (ZERO,) * n
    b = b if b != 0 else (ZERO,) * n
    return tuple(x.hull(y) for x, y in zip(a, b))
