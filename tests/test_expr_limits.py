"""The expression parser (cards, model files) refuses hostile input with an ExpressionError, quickly."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
import sympy

from velm.benchmarks.compiled import compile_exprs
from velm.errors import ExpressionError
from velm.expr import MAX_LENGTH, MAX_NESTING, parse_arith, symbol

DEEP = {
    "parentheses": lambda k: "(" * k + "x" + ")" * k,
    "signs": lambda k: "-" * k + "x",
    "functions": lambda k: "sin(" * k + "x" + ")" * k,
    "exponents": lambda k: "x" + "**x" * k,
    "where": lambda k: "where(x <= 1, " * k + "x" + ", 1)" * k,
    "min": lambda k: "min(x, " * k + "y" + ")" * k,
}


@pytest.mark.parametrize("kind", sorted(DEEP))
def test_deep_nesting_is_an_expression_error(kind):
    for depth in (MAX_NESTING + 1, 3000):
        with pytest.raises(ExpressionError, match="nested too deeply"):
            parse_arith(DEEP[kind](depth), ["x", "y"])


@pytest.mark.parametrize("kind", sorted(DEEP))
def test_deepest_accepted_expression_parses_and_compiles_with_600_frames_in_use(kind):
    """Parsing, sympy and lambdify of the deepest accepted expression fit in 400 frames."""

    def call_at_depth(n, fn):
        return fn() if n == 0 else call_at_depth(n - 1, fn)

    def build():
        e = parse_arith(DEEP[kind](MAX_NESTING - 1), ["x", "y"])
        fn = sympy.lambdify([symbol("x"), symbol("y")], [e], modules="numpy", cse=True)
        with np.errstate(all="ignore"):
            return fn(np.array([0.5]), np.array([0.25]))

    old = sys.getrecursionlimit()
    sys.setrecursionlimit(1000)
    try:
        call_at_depth(600, build)
    finally:
        sys.setrecursionlimit(old)


def test_long_sums_are_loops_and_fast():
    t0 = time.perf_counter()
    e = parse_arith(" + ".join(f"{k}*x*y" for k in range(5000)), ["x", "y"])
    assert e == sympy.Integer(sum(range(5000))) * symbol("x") * symbol("y")
    assert time.perf_counter() - t0 < 20.0  # a hang guard: quadratic work would take minutes
    with pytest.raises(ExpressionError, match="too long"):
        parse_arith("x" * (MAX_LENGTH + 1), ["x"])


@pytest.mark.parametrize("text,fragment", [
    ("9**9**9", "too large"),
    ("x**100000", "too large"),
    ("2**(10**9/3)", "too large to compute exactly"),
    ("(3/2)**(10**6)", "too large to compute exactly"),
    ("1e999999999", "out of range"),
    ("1" * 5000, "at most 400 digits"),
    ("1e400*x", "too large for double precision"),
    ("x/0", "division by the constant zero"),
    ("x/(1-1)", "division by the constant zero"),
    ("0**-1", "division by zero"),
    ("log(0)", "not finite"),
    ("sqrt(-1)*x", "not real"),
    ("10**400 * x", "too large for double precision"),
    ("x*exp(exp(1e308))", "overflows double precision"),
    ("max(" + ", ".join(["x"] * 100) + ")", "too many arguments"),
    ("where(x, 1, 2)", "expected a condition"),
    ("x <= 1", "not allowed here"),
])
def test_hostile_expressions(text, fragment):
    t0 = time.perf_counter()
    with pytest.raises(ExpressionError, match=fragment):
        parse_arith(text, ["x"])
    assert time.perf_counter() - t0 < 10.0  # a hang guard: evaluating any of these would not end


def test_exact_constants_at_the_ends_of_the_double_range_still_parse():
    tiny = parse_arith("5e-324*x", ["x"])
    huge = parse_arith("1.7976931348623157e308*x", ["x"])
    f = compile_exprs([tiny, huge], ["x"])
    assert [float(v) for v in f(1.0)] == [5e-324, 1.7976931348623157e308]
    assert parse_arith("2**1000 / 2**999", ["x"]) == 2


def test_where_inside_a_condition_simulates_and_prints_back():
    """sympy folds a where() inside a comparison into ITE, which lambdify's numpy code cannot run."""
    from velm.expr import expr_to_text

    e = parse_arith("where(where(x <= 0, 2, y) - y <= 1, x*y, 0.5)", ["x", "y"])
    f = compile_exprs([e], ["x", "y"])
    x, y = np.array([1.0, -1.0, 1.0]), np.array([2.0, 2.0, 0.5])
    expected = np.where(np.where(x <= 0, 2, y) - y <= 1, x * y, 0.5)
    np.testing.assert_array_equal(f(x, y)[0], expected)
    assert parse_arith(expr_to_text(e), ["x", "y"]) == e


def test_integers_beyond_int64_simulate():
    """numpy makes an object array of a huge Python int, on which np.cos raises TypeError."""
    from velm.model import SymbolicModel

    e = parse_arith("x*cos(10**30) + 10**19*x", ["x"])
    value = compile_exprs([e], ["x"])(np.array([1.0, 2.0]))[0]
    assert value.dtype == float and np.all(np.isfinite(value))
    np.testing.assert_allclose(compile_exprs([parse_arith("10**19*x", ["x"])], ["x"])(np.array([3.0]))[0], [3e19])
    m = SymbolicModel(["x"], ["u"], ["x*cos(10**30) + u"], 0.0)
    assert np.all(np.isfinite(m.predict(np.ones((2, 1)), np.ones((2, 1)))))
