"""Soundness of velm.spec box bounds under rounding: inexact decimal constants, arbitrary double boxes."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import sympy
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from velm.errors import SpecError
from velm.expr import symbol
from velm import rounding as R
from velm.spec._compile import _constant
from velm.spec import parse

NAMES = ["x", "y", "z"]
SYMS = [symbol(n) for n in NAMES]
SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

decimal = st.sampled_from(["0.1", "0.3", "0.7", "1.1", "2.4", "0.20944", "3.3", "1/3", "2/7", "1e-3"])
name = st.sampled_from(NAMES)
lin_text = st.lists(st.tuples(st.sampled_from(["+", "-"]), decimal, name), min_size=1, max_size=3).map(
    lambda ts: " ".join(f"{s} {c}*{v}" for s, c, v in ts)
)
poly_term = st.one_of(
    st.tuples(decimal, name, name).map(lambda t: f"{t[0]}*{t[1]}*{t[2]}"),
    st.tuples(name, decimal).map(lambda t: f"({t[0]} - {t[1]})**2"),
    st.tuples(decimal, name).map(lambda t: f"{t[0]}*{t[1]}**3"),
    st.tuples(lin_text, st.sampled_from(["3", "7"])).map(lambda t: f"({t[0]})/{t[1]}"),
)
# bare monomials: their bound is the enclosure itself, with no later widening to hide an error
bare = st.one_of(
    st.tuples(st.sampled_from(["", "-"]), name, st.integers(2, 5)).map(lambda t: f"{t[0]}{t[1]}**{t[2]} <= 0"),
    st.tuples(st.sampled_from(["", "-"]), name, name, name).map(lambda t: f"{t[0]}{t[1]}*{t[2]}*{t[3]} < 0"),
    st.tuples(st.sampled_from(["", "-"]), name, decimal).map(lambda t: f"{t[0]}({t[1]} - {t[2]})**3 <= 0"),
    st.tuples(st.sampled_from(["", "-"]), name, name).map(lambda t: f"{t[0]}{t[1]}*{t[2]} <= 0"),
)
atom_text = st.one_of(
    bare,
    st.tuples(lin_text, st.sampled_from(["<=", "<", ">=", ">"]), decimal).map(" ".join),
    st.tuples(poly_term, st.sampled_from(["+", "-"]), lin_text, st.sampled_from(["<=", ">"]), decimal).map(" ".join),
)
coord = st.floats(-10, 10, allow_nan=False, allow_subnormal=True)


def parse_or_skip(text: str):
    try:
        return parse(text, NAMES)
    except SpecError as err:  # generated terms may cancel, e.g. "0.3*x/3 - 0.1*x"
        assert "cancel out" in str(err), text
        assume(False)


def exact_g(atom, point) -> Fraction:
    sub = {s: sympy.Rational(Fraction(float(v)).numerator, Fraction(float(v)).denominator) for s, v in zip(SYMS, point)}
    r = sympy.Rational(atom.expr.xreplace(sub))
    return Fraction(int(r.p), int(r.q))


@SETTINGS
@given(atom_text, st.lists(st.tuples(coord, coord), min_size=3, max_size=3), st.data())
def test_atom_upper_bounds_exact_and_computed_g(text, pairs, data):
    spec = parse_or_skip(text)
    lo = np.array([min(p) for p in pairs])
    hi = np.array([max(p) for p in pairs])
    upper = spec.g_upper(lo, hi)
    corners = np.array([[lo[i] if (c >> i) & 1 == 0 else hi[i] for i in range(3)] for c in range(8)])
    ts = np.array(data.draw(st.lists(st.tuples(*[st.floats(0, 1)] * 3), min_size=2, max_size=4)))
    points = np.concatenate([corners, np.clip(lo + ts * (hi - lo), lo, hi)])
    # against the double evaluation that holds()/loss() use
    assert np.all(upper >= spec.g_values(points)), text
    # against the exact rational g of the formula (decimals read exactly)
    for k, atom in enumerate(spec.atoms):
        for p in points:
            assert Fraction(float(upper[k])) >= exact_g(atom, p), (text, p)


@SETTINGS
@given(atom_text, st.tuples(coord, coord, coord))
def test_degenerate_box_is_nearly_tight(text, s):
    spec = parse_or_skip(text)
    S = np.array(s)
    g = spec.g_values(S)
    upper = spec.g_upper(S, S)
    assert np.all(upper >= g)
    assert np.all(upper - g <= 1e-12 * (1 + np.abs(g)) + 1e-12 * 1000), text


finite = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True)


@settings(max_examples=400, deadline=None)
@given(finite, finite)
def test_rounding_helpers_bound_exact_and_nearest_results(a, b):
    A, B = np.float64(a), np.float64(b)
    with np.errstate(over="ignore"):
        rn_sum, rn_prod = A + B, A * B
    exact_sum, exact_prod = Fraction(a) + Fraction(b), Fraction(a) * Fraction(b)
    for fn, exact, rn, side in ((R.add_up, exact_sum, rn_sum, 1), (R.add_down, exact_sum, rn_sum, -1),
                                (R.mul_up, exact_prod, rn_prod, 1), (R.mul_down, exact_prod, rn_prod, -1)):
        with np.errstate(all="ignore"):
            v = float(fn(A, B))
        assert not np.isnan(v)
        if side > 0:
            assert v >= rn and (v == np.inf or Fraction(v) >= exact)
        else:
            assert v <= rn and (v == -np.inf or Fraction(v) <= exact)


def test_exact_operations_are_not_widened():
    a = np.array([6.0, 0.5, -3.0, 2.0**-5, 0.0])
    b = np.array([8.0, 0.25, 7.0, 1.0, 3.3])
    for fn in (R.mul_up, R.mul_down):
        np.testing.assert_array_equal(fn(a, b), a * b)
    for fn in (R.add_up, R.add_down):
        np.testing.assert_array_equal(fn(a, b), a + b)
    # inexact ones are: 0.1 + 0.2 rounds up to 0.30000000000000004, 0.1 * 3 likewise
    assert R.add_down(np.float64(0.1), np.float64(0.2)) < 0.1 + 0.2 == R.add_up(np.float64(0.1), np.float64(0.2))
    assert R.mul_down(np.float64(0.1), np.float64(3.0)) < 0.1 * 3.0 == R.mul_up(np.float64(0.1), np.float64(3.0))
    big = np.float64(1e308)
    with np.errstate(all="ignore"):
        assert R.add_up(-big, -big) == -np.finfo(float).max and R.add_down(-big, -big) == -np.inf


def test_rounding_of_an_inexact_coefficient_times_a_state():
    # the double above 1/10 times this x rounds to below the exact (1/10)*x: the bound must still cover it
    x = 0.7326614361869503
    _near, _lo, c_hi = _constant(Fraction(1, 10))
    assert Fraction(c_hi * x) < Fraction(1, 10) * Fraction(x)
    for text, g_exact in (("0.1*x <= 0", Fraction(1, 10) * Fraction(x)),
                          ("0.1*x + 0.1*y <= 0", Fraction(1, 5) * Fraction(x))):
        spec = parse(text, NAMES)
        assert Fraction(float(spec.g_upper([x, x, 0.0], [x, x, 0.0])[0])) >= g_exact


def test_rational_enclosure():
    for text in ["1/10", "1/3", "-2/7", "5", "1/1024"]:
        p, q = text.split("/") if "/" in text else (text, "1")
        value = Fraction(int(p), int(q))
        near, lo, hi = _constant(value)
        assert Fraction(lo) <= value <= Fraction(hi) and lo <= near <= hi
        assert near == float(value)
        assert (lo == hi) == (Fraction(near) == value)
