"""velm.interval against python-flint arb at 200 bits: every enclosure must contain the exact value."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import sympy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from arb_oracle import arb_eval  # noqa: E402

from velm.errors import ExpressionError  # noqa: E402
from velm.expr import parse_arith, symbol  # noqa: E402
from velm.interval import PI, Interval, eval_sympy  # noqa: E402

ctx.prec = 200
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _inside(y: arb, iv: Interval, i: int = 0) -> bool:
    """False iff the 200-bit ball of the exact value is certainly outside the enclosure (a ball that
    straddles an endpoint within 2^-200 cannot be decided and counts as inside)."""
    lo, hi = float(np.ravel(iv.lo)[i]), float(np.ravel(iv.hi)[i])
    if math.isnan(lo) or math.isnan(hi):
        return False
    out_lo = lo != -math.inf and y < arb(lo)
    out_hi = hi != math.inf and y > arb(hi)
    return not (out_lo or out_hi)


# ------------------------------------------------------------------ adversarial interval strategy
finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e300, max_value=1e300)


@st.composite
def near_half_pi(draw) -> float:
    k = draw(st.integers(-20000, 20000))
    base = k * math.pi / 2
    ulps = draw(st.integers(-4, 4))
    x = base
    for _ in range(abs(ulps)):
        x = math.nextafter(x, math.inf if ulps > 0 else -math.inf)
    return x + draw(st.sampled_from([0.0, 1e-12, -1e-12, 1e-6, -1e-6]))


tiny = st.floats(min_value=-1e-300, max_value=1e-300, allow_nan=False)
around0 = st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False)
huge = st.floats(min_value=1e200, max_value=1e300).flatmap(lambda x: st.sampled_from([x, -x]))
moderate = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)
point = st.one_of(finite, near_half_pi(), tiny, around0, huge, moderate, st.sampled_from([0.0, -0.0, 5e-324, -5e-324]))


@st.composite
def intervals(draw, pts=point) -> tuple[float, float]:
    a = draw(pts)
    mode = draw(st.sampled_from(["point", "pair", "width"]))
    if mode == "point":
        b = a
    elif mode == "pair":
        b = draw(pts)
    else:
        b = a + draw(st.sampled_from([1e-15, 1e-9, 1e-3, 0.5, 1.6, 3.2, 7.0])) * max(1.0, abs(a))
        if not math.isfinite(b):
            b = a
    return (min(a, b), max(a, b))


def _samples(lo: float, hi: float, extra: list[float] | None = None) -> list[float]:
    xs = [lo, hi, lo * 0.5 + hi * 0.5]
    if lo < hi:
        xs += [math.nextafter(lo, math.inf), math.nextafter(hi, -math.inf)]
        xs += list(np.random.default_rng(0).uniform(lo, hi, 3)) if math.isfinite(hi - lo) else []
    for x in extra or []:
        if lo <= x <= hi:
            xs.append(x)
    return [x for x in xs if lo <= x <= hi and math.isfinite(x)]


def _extrema(lo: float, hi: float) -> list[float]:
    """Doubles next to k*pi/2 inside [lo, hi] (where sin/cos attain their extrema), when few."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo > 20 or abs(lo) > 1e6:
        return []
    out = []
    for k in range(math.floor(lo / (math.pi / 2)) - 1, math.ceil(hi / (math.pi / 2)) + 2):
        x = k * (math.pi / 2)
        out += [x, math.nextafter(x, math.inf), math.nextafter(x, -math.inf)]
    return out


# ------------------------------------------------------------------ binary operations
@SETTINGS
@given(intervals(), intervals(), st.sampled_from(["+", "-", "*", "/"]))
def test_binary_ops_contain_exact(a, b, op):
    A, B = Interval(*a), Interval(*b)
    res = {"+": A + B, "-": A - B, "*": A * B, "/": A / B}[op]
    assert np.all(res.lo <= res.hi) or op == "/"
    for x in _samples(*a):
        for y in _samples(*b):
            if op == "/" and y == 0:
                continue
            ex = {"+": arb(x) + arb(y), "-": arb(x) - arb(y), "*": arb(x) * arb(y), "/": arb(x) / arb(y)}[op]
            assert _inside(ex, res), (a, b, op, x, y, res)


def test_division_by_zero_containing_interval_is_unbounded():
    r = Interval(1.0, 2.0) / Interval(-1.0, 1.0)
    assert r.lo == -math.inf and r.hi == math.inf
    assert Interval(-1.0, 1.0).contains_zero()


@SETTINGS
@given(intervals(), st.integers(-5, 7))
def test_integer_powers(a, n):
    A = Interval(*a)
    if n < 0 and A.contains_zero():
        r = A.ipow(n)
        assert r.lo == -math.inf and r.hi == math.inf
        return
    r = A**n
    for x in _samples(*a, extra=[0.0]):
        if n < 0 and x == 0:
            continue
        assert _inside(arb(x) ** n, r), (a, n, x, r)


# ------------------------------------------------------------------ unary functions
@SETTINGS
@given(intervals())
def test_sin_cos_contain_exact(a):
    A = Interval(*a)
    s, c = A.sin(), A.cos()
    assert -1.0 <= s.lo <= s.hi <= 1.0 and -1.0 <= c.lo <= c.hi <= 1.0
    for x in _samples(*a, extra=_extrema(*a)):
        assert _inside(arb(x).sin(), s), (a, x, s)
        assert _inside(arb(x).cos(), c), (a, x, c)


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 101, 4000, -3, -7])
def test_trig_extrema_near_multiples_of_half_pi(k):
    c = k * math.pi / 2
    for w in (1e-14, 1e-9, 1e-3):
        A = Interval(c - w, c + w)
        s, co = A.sin(), A.cos()
        for x in (c - w, c, c + w, math.nextafter(c, math.inf), math.nextafter(c, -math.inf)):
            if not (A.lo <= x <= A.hi):
                continue
            assert _inside(arb(x).sin(), s) and _inside(arb(x).cos(), co)
        # the exact extremum of sin/cos at k pi / 2, when inside the interval, must be enclosed as well
        exact = arb.pi() * k / 2
        if arb(float(A.lo)) < exact < arb(float(A.hi)):
            assert _inside(exact.sin(), s) and _inside(exact.cos(), co)


@SETTINGS
@given(intervals())
def test_sqrt_abs_exp_log_tanh(a):
    A = Interval(*a)
    lo, hi = a
    ab = abs(A)
    for x in _samples(lo, hi, extra=[0.0]):
        assert _inside(abs(arb(x)), ab)
    if hi >= 0:
        r = A.sqrt()
        for x in _samples(max(lo, 0.0), hi):
            assert _inside(arb(x).sqrt(), r), (a, x, r)
    if hi < 700:
        e = A.exp()
        for x in _samples(lo, hi):
            if x > -700:
                assert _inside(arb(x).exp(), e), (a, x, e)
    if hi > 0:
        lg = A.log()
        for x in _samples(max(lo, 5e-324), hi):
            if x > 0:
                assert _inside(arb(x).log(), lg), (a, x, lg)
    th = A.tanh()
    for x in _samples(lo, hi):
        assert _inside(arb(x).tanh(), th)


@given(st.integers(-10**30, 10**30), st.integers(1, 10**30))
@settings(max_examples=200, deadline=None)
def test_from_rational_encloses_and_is_tight(p, q):
    iv = Interval.from_rational(p, q)
    exact = Fraction(p, q)
    lo, hi = float(iv.lo), float(iv.hi)
    assert Fraction(lo) <= exact <= Fraction(hi)
    assert hi == lo or math.nextafter(lo, math.inf) == hi


def test_decimal_constant_is_not_the_double():
    iv = Interval.from_rational(1, 10)
    assert iv.lo < iv.hi  # 0.1 is not a double: the enclosure has width one ulp
    assert Fraction(float(iv.lo)) < Fraction(1, 10) < Fraction(float(iv.hi))
    assert PI.lo < PI.hi and _inside(arb.pi(), PI)


def test_mid_rad_contains():
    iv = Interval(np.array([-1.0, 0.0, 1e300]), np.array([3.0, 0.0, 1.1e300]))
    assert np.all(iv.contains(iv.mid))
    assert np.all(iv.mid - iv.rad <= iv.lo) and np.all(iv.mid + iv.rad >= iv.hi)
    assert Interval.from_number(0.5).contains(0.5)


# ------------------------------------------------------------------ eval_sympy
EXPRS = [
    "0.1*x**2 + sin(x)/3 - pi*y",
    "cos(x*y) - 0.3*y**3 + 1/(2 + y**2)",
    "(x - y)**2 - x**2 + 2*x*y - y**2",
    "sqrt(x**2 + 1) * exp(-0.5*y) + abs(x - 0.7)",
    "tanh(3*x) + max(x, y) - min(x, 0.25) + where(x > 0, x, -x)",
]


@pytest.mark.parametrize("text", EXPRS)
def test_eval_sympy_encloses_arb(text):
    x, y = symbol("x"), symbol("y")
    e = parse_arith(text, ["x", "y"])
    rng = np.random.default_rng(1)
    for _ in range(20):
        c = rng.uniform(-2, 2, 2)
        w = rng.choice([0.0, 1e-9, 0.01, 0.5], 2)
        X, Y = Interval(c[0] - w[0], c[0] + w[0]), Interval(c[1] - w[1], c[1] + w[1])
        r = eval_sympy(e, {x: X, y: Y})
        for px in (X.lo, X.hi, X.mid):
            for py in (Y.lo, Y.hi, Y.mid):
                val = arb_eval(e, {x: arb(float(px)), y: arb(float(py))})
                assert _inside(val, r), (text, px, py, r)


def test_eval_sympy_rejects_unknown():
    x = symbol("x")
    with pytest.raises(ExpressionError):
        eval_sympy(sympy.gamma(x), {x: Interval(1.0, 2.0)})
    with pytest.raises(ExpressionError):
        eval_sympy(x + symbol("y"), {x: Interval(1.0, 2.0)})
