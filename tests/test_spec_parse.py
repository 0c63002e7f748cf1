"""velm.spec: the corpus of valid formulas (truth values, normal form, coefficients) and of invalid ones."""

from __future__ import annotations

import numpy as np
import pytest
import sympy

from velm.errors import SpecError
from velm.expr import symbol
from velm.spec import STRICT_ZERO_LOSS, Spec, parse

LALO = (
    "not (-3.30 <= x1 <= 1.25 and -3.45 <= x2 <= 1.10 and -3.00 <= x3 <= 1.55 and -2.10 <= x4 <= 2.45"
    " and -3.50 <= x5 <= 1.05 and -4.40 <= x6 <= 1.05 and -4.05 <= x7 <= 0.50)"
)
LALO_NAMES = [f"x{i}" for i in range(1, 8)]
PLANAR = ["x", "y", "vx", "vy"]
CARTPOLE = ["x", "x_dot", "theta", "theta_dot"]

# (text, names, [(state, expected truth), ...]) -- the ten benchmark formulas of shared/benchmarks.md first
VALID = [
    ("abs(theta) <= 0.4", ["theta", "omega"], [((0.0, 9.0), True), ((0.4, 0), True), ((-0.4, 0), True),
                                               ((0.41, 0), False), ((-0.5, 0), False)]),
    ("x <= 0", ["x", "v"], [((0.0, 1.0), True), ((-1.0, 0), True), ((1e-300, 0), False)]),
    ("not (0 <= x <= 1 and 2 <= y <= 3)", PLANAR, [((0.5, 2.5, 0, 0), False), ((0, 2, 0, 0), False),
                                                  ((1, 3, 5, 5), False), ((-0.01, 2.5, 0, 0), True),
                                                  ((0.5, 3.01, 0, 0), True), ((0, 0, 0, 0), True)]),
    ("not (1 <= x <= 2 and 1 <= y <= 2)", PLANAR, [((1.5, 1.5, 0, 0), False), ((0.99, 1.5, 0, 0), True),
                                                  ((2, 2, 0, 0), False), ((2.01, 2, 0, 0), True)]),
    ("x**2 + y**2 <= 100", PLANAR, [((6, 8, 0, 0), True), ((6, 8.01, 0, 0), False), ((0, -10, 9, 9), True),
                                    ((-7.1, 7.1, 0, 0), False)]),
    ("abs(x) <= 2.4 and abs(theta) <= 0.20944", CARTPOLE, [((2.4, 0, 0.2, 0), True), ((2.5, 0, 0, 0), False),
                                                           ((0, 0, -0.20945, 0), False), ((-2.4, 9, -0.20944, 9), True)]),
    ("abs(x) <= 0.9 and abs(theta) <= 0.2", CARTPOLE, [((0.9, 0, 0.2, 0), True), ((0.91, 0, 0, 0), False),
                                                       ((0, 0, 0.21, 0), False)]),
    ("abs(x) <= 0.9 and abs(theta) <= 1.5", CARTPOLE, [((0, 0, 1.5, 0), True), ((0, 0, -1.6, 0), False)]),
    (LALO, LALO_NAMES, [((1.2, 1.05, 1.5, 2.4, 1.0, 0.1, 0.45), False),  # the initial box is inside the unsafe box
                        ((1.26, 1.05, 1.5, 2.4, 1.0, 0.1, 0.45), True),
                        ((1.2, 1.05, 1.5, 2.4, 1.0, 0.1, 0.51), True),
                        ((-3.30, -3.45, -3.00, -2.10, -3.50, -4.40, -4.05), False),
                        ((-3.31, 0, 0, 0, 0, 0, 0), True)]),
    # sugar and other shapes
    ("not (0 <= x and x <= 1 and 2 <= y and y <= 3)", PLANAR, [((0.5, 2.5, 0, 0), False), ((0.5, 1.9, 0, 0), True)]),
    ("2*x - y <= 1", ["x", "y"], [((1, 1), True), ((1, 0.9), False), ((0, -1), True)]),
    ("x <= 2*y + 3", ["x", "y"], [((5, 1), True), ((5.1, 1), False)]),
    ("-(x - 1) <= 0", ["x"], [((1,), True), ((0.9,), False)]),
    ("x / 4 + y / 2 < 1", ["x", "y"], [((2, 1), False), ((2, 0.9), True)]),
    ("abs(x) >= 1", ["x"], [((1,), True), ((-1,), True), ((0.5,), False), ((-0.99,), False)]),
    ("abs(x) > 1", ["x"], [((1,), False), ((-1.5,), True)]),
    ("abs(x - 1) + abs(y) <= 1", ["x", "y"], [((1, 1), True), ((0.5, 0.5), True), ((0, 0.1), False), ((2.5, 0), False)]),
    ("abs(x) <= abs(y)", ["x", "y"], [((1, -1), True), ((1, 2), True), ((-2, 1), False)]),
    ("1 >= abs(x)", ["x"], [((1,), True), ((-1.1,), False)]),
    ("x > 0 or y > 0", ["x", "y"], [((0, 0), False), ((0, 1), True), ((-1, 0.1), True)]),
    ("not (x <= 0)", ["x"], [((0,), False), ((1e-9,), True)]),
    ("not not x <= 0", ["x"], [((0,), True), ((1,), False)]),
    ("not (x < 0 or (y >= 1 and not y > 2))", ["x", "y"], [((0, 0), True), ((0, 1.5), False), ((0, 3), True),
                                                         ((-1, 3), False)]),
    ("x*y <= 1 and (x - 1)**2 + y**2 < 4", ["x", "y"], [((1, 1), True), ((2, 1), False), ((3, 0), False), ((2.9, 0), True)]),
    ("0 <= x < 1 <= y", ["x", "y"], [((0, 1), True), ((1, 1), False), ((0.5, 0.9), False)]),
    ("x**3 - 2*x*y >= -1", ["x", "y"], [((0, 0), True), ((-1, 0), True), ((-1.1, 0), False)]),
    ("0.1*x + 0.2*y <= 0.3", ["x", "y"], [((1, 0.99), True), ((1, 1.01), False), ((-3, 2), True)]),
    ("(x + y) / 2 <= 0 and x - y <= 0", ["x", "y"], [((-1, 0), True), ((1, -1), False)]),
    ("theta <= 0.4 and -theta <= 0.4", ["theta"], [((0.4,), True), ((-0.41,), False)]),
    # comparisons of numbers only are constants; abs can expand into constant atoms
    ("x <= 1 or 2 <= 1", ["x"], [((1,), True), ((2,), False)]),
    ("x <= 1 and 1 <= 2", ["x"], [((1,), True), ((2,), False)]),
    ("abs(x) >= x", ["x"], [((1,), True), ((-1,), True), ((0,), True)]),
    ("2*x < abs(x)", ["x"], [((-1,), True), ((0,), False), ((1,), False)]),
]


@pytest.mark.parametrize("text,names,cases", VALID, ids=[v[0][:40] for v in VALID])
def test_valid_corpus_truth_and_loss(text, names, cases):
    spec = parse(text, names)
    S = np.array([c[0] for c in cases], dtype=float)
    want = np.array([c[1] for c in cases])
    got = spec.holds(S)
    assert got.shape == (len(cases),)
    np.testing.assert_array_equal(got, want)
    loss = spec.loss(S)
    np.testing.assert_array_equal(loss == 0, want)
    assert np.all(loss >= 0)
    # each state's degenerate box is bounded by the box loss, and the normal form parses back to the same atoms
    assert np.all(spec.box_loss(S, S) >= loss)
    again = parse(str(spec), names)
    assert [(a.expr, a.strict) for a in again.atoms] == [(a.expr, a.strict) for a in spec.atoms]
    np.testing.assert_array_equal(again.holds(S), want)


def test_normal_form_of_sugar():
    assert str(parse("abs(theta) <= 0.4", ["theta"])) == "theta <= 0.4 and theta >= -0.4"
    assert str(parse("not (0 <= x <= 1 and 2 <= y <= 3)", ["x", "y"])) == "x < 0 or x > 1 or y < 2 or y > 3"
    assert str(parse("abs(x) >= 1", ["x"])) == "x >= 1 or x <= -1"
    assert str(parse("x <= 2*y + 3", ["x", "y"])) == "x - 2*y <= 3"
    assert str(parse("not (x <= 1 or y <= 1) or x + y < 0", ["x", "y"])) == "(x > 1 and y > 1) or x + y < 0"
    assert str(parse("x**2 + y**2 <= 100", ["x", "y"])) == "x**2 + y**2 <= 100"


def test_atoms_and_coefficients():
    spec = parse("2*x - y <= 1", ["x", "y"])
    (a,) = spec.atoms
    assert a.linear and not a.strict and spec.is_linear
    np.testing.assert_array_equal(a.coeffs, [2.0, -1.0])
    assert a.const == -1.0 and a.text_pos == 0
    assert a.expr == 2 * symbol("x") - symbol("y") - 1

    (b,) = parse("0.1*x + 0.2*y <= 0.3", ["x", "y"]).atoms
    assert b.coeffs_exact == (sympy.Rational(1, 10), sympy.Rational(1, 5))
    assert b.const_exact == sympy.Rational(-3, 10)
    assert b.coeffs[0] == 0.1 and b.const == -0.3

    (c,) = parse("x / 3 <= 1", ["x"]).atoms
    assert c.coeffs_exact == (sympy.Rational(1, 3),)

    (d,) = parse("-(x - 1) <= 0", ["x"]).atoms
    np.testing.assert_array_equal(d.coeffs, [-1.0])
    assert d.const == 1.0

    neg = parse("not (x <= 1)", ["x"]).atoms[0]  # x > 1, i.e. 1 - x < 0
    assert neg.strict and neg.const == 1.0 and list(neg.coeffs) == [-1.0]

    poly = parse("x <= 1 and x**2 + y**2 <= 100", ["x", "y"])
    assert not poly.is_linear
    assert poly.atoms[0].linear and not poly.atoms[1].linear
    assert poly.atoms[1].coeffs is None and poly.atoms[1].const_exact is None
    assert poly.atoms[1].text_pos == 11
    assert poly.atoms[1].expr == symbol("x") ** 2 + symbol("y") ** 2 - 100
    # a product that expands to a linear function is linear
    assert parse("x*(y + 1) - x*y <= 1", ["x", "y"]).is_linear
    # repeated atoms are stored once
    assert len(parse("x <= 1 and (y <= 0 or x <= 1)", ["x", "y"]).atoms) == 2


def test_strict_atom_at_zero_and_combine():
    spec = parse("x < 1", ["x"])
    assert not spec.holds([1.0]) and spec.loss([1.0]) == STRICT_ZERO_LOSS
    assert spec.loss([0.5]) == 0 and spec.loss([3.0]) == 2.0
    spec = parse("x <= 0 or y < 0", ["x", "y"])
    np.testing.assert_array_equal(spec.combine([[1.0, 2.0], [1.0, 0.0], [3.0, -1.0], [np.nan, 5.0]]),
                                  [1.0, STRICT_ZERO_LOSS, 0.0, 5.0])
    conj = parse("x <= 0 and y <= 0", ["x", "y"])
    assert conj.combine([np.nan, -1.0]) == np.inf


def test_shapes_and_special_values():
    spec = parse("abs(x) <= 1 and y <= 0", ["x", "y"])
    S = np.zeros((2, 3, 2))
    assert spec.holds(S).shape == (2, 3) and spec.loss(S).shape == (2, 3)
    assert spec.g_values(S).shape == (2, 3, 3)
    assert spec.holds([0.0, 0.0]).shape == ()
    assert not spec.holds([np.nan, 0.0]) and spec.loss([np.nan, 0.0]) == np.inf
    assert not spec.holds([np.inf, 0.0]) and spec.loss([np.inf, 0.0]) == np.inf
    assert spec.holds([0.0, -np.inf]) and spec.loss([0.0, -np.inf]) == 0
    with pytest.raises(SpecError, match="last axis of length 2"):
        spec.holds([1.0, 2.0, 3.0])


def test_box_loss_by_hand():
    spec = parse("x**2 + y**2 <= 100", ["x", "y"])
    assert spec.box_loss([0, 0], [6, 8]) == 0  # the corner (6, 8) is on the circle: exact arithmetic
    assert spec.box_loss([-6, -8], [6, 8]) == 0
    assert spec.box_loss([0, 0], [6, 9]) == pytest.approx(17.0)
    obstacle = parse("not (0 <= x <= 1 and 2 <= y <= 3)", ["x", "y"])
    assert obstacle.box_loss([-1, -1], [-0.5, 5]) == 0  # left of the obstacle
    # inside: Definition 4 takes the min over the atoms of each atom's max over the box (0.75), an upper
    # bound of the true max of the loss over the box (0.5, at the centre)
    assert obstacle.box_loss([0.25, 2.25], [0.75, 2.75]) == 0.75
    assert obstacle.loss([0.5, 2.5]) == 0.5
    assert obstacle.box_loss([-1, 0], [2, 1]) == 0  # below it
    assert obstacle.box_loss([0.5, 1.0], [0.6, 2.5]) > 0  # overlaps it
    pend = parse("abs(theta) <= 0.4", ["theta"])
    lo = np.array([[-0.1], [0.3], [-np.inf]])
    hi = np.array([[0.1], [0.5], [0.0]])
    np.testing.assert_array_equal(pend.box_loss(lo, hi) > 0, [False, True, True])
    assert pend.box_loss(lo, hi)[2] == np.inf
    assert parse("x <= 0", ["x"]).box_loss([-np.inf], [-1.0]) == 0
    with pytest.raises(SpecError, match="lo <= hi"):
        pend.box_loss([1.0], [0.0])


def test_double_semantics_on_a_decimal_boundary():
    # (1, 1) is exactly on 0.1*x + 0.2*y = 0.3, but in doubles 0.1 + 0.2 - 0.3 = 5.5e-17 > 0: holds() follows
    # the documented double arithmetic (and loss agrees with it), the box bound covers both readings
    spec = parse("0.1*x + 0.2*y <= 0.3", ["x", "y"])
    assert not spec.holds([1.0, 1.0])
    assert 0 < spec.loss([1.0, 1.0]) < 1e-16
    assert spec.box_loss([1.0, 1.0], [1.0, 1.0]) >= spec.loss([1.0, 1.0])


def test_box_loss_covers_exact_decimals():
    # 0.1 is not a double: the bound must cover the exact rational coefficient, not only the rounded one
    spec = parse("0.1*x <= 0.3", ["x"])
    assert spec.g_upper([3.0], [3.0])[0] >= 0  # exactly 0.1*3 - 0.3 = 0
    third = parse("x / 3 <= 1", ["x"])
    assert third.g_upper([3.0], [3.0])[0] >= 0  # exactly 0


def test_spec_object_basics():
    spec = parse("x <= 1", ["x", "y"])
    assert isinstance(spec, Spec) and spec.text == "x <= 1" and spec.names == ("x", "y") and spec.n == 2
    assert "x <= 1" in repr(spec)


def test_pickle_and_copy():
    import copy
    import pickle

    spec = parse("not (abs(x) <= 1 and x*y < 2)", ["x", "y"])
    S = np.array([[0.5, 1.0], [0.5, 5.0], [2.0, 0.0]])
    for other in (pickle.loads(pickle.dumps(spec)), copy.deepcopy(spec)):
        assert str(other) == str(spec) and other.names == spec.names
        np.testing.assert_array_equal(other.loss(S), spec.loss(S))
    atom = pickle.loads(pickle.dumps(spec.atoms[-1]))
    assert atom.expr == spec.atoms[-1].expr and atom.strict == spec.atoms[-1].strict
    np.testing.assert_array_equal(atom.value(S), spec.atoms[-1].value(S))


# (text, names, message fragment, caret position)
INVALID = [
    ("", ["x"], "empty", 0),
    ("   ", ["x"], "empty", 0),
    ("x + 1", ["x"], "expected a comparison", 0),
    ("x <= 1 and y", ["x", "y"], "expected a comparison", 11),
    ("x <= 1 and (y <= 2 or 3)", ["x", "y"], "found a number", 22),
    ("not x", ["x"], "expected a comparison", 4),
    ("x == 1", ["x"], "'==' is not supported", 2),
    ("0 <= x == 1", ["x"], "'==' is not supported", 7),
    ("z <= 1", ["x", "y"], "unknown name 'z'", 0),
    ("x + 2*zeta <= 1", ["x", "y"], "state variables are: x, y", 6),
    ("sin(x) <= 1", ["x"], "function 'sin' is not allowed", 0),
    ("x <= 1 and exp(x) <= 1", ["x"], "the only function is abs", 11),
    ("max(x, 1) <= 1", ["x"], "not allowed", 0),
    ("x/y <= 1", ["x", "y"], "division by an expression of the state", 1),
    ("x / (2 - 2) <= 1", ["x"], "division by zero", 2),
    ("x**y <= 1", ["x", "y"], "exponent must be a constant", 1),
    ("x**0.5 <= 1", ["x"], "non-negative integer", 1),
    ("2 + x**-1 <= 1", ["x"], "non-negative integer", 5),
    ("x**100 <= 1", ["x"], "too large", 1),
    ("(x <= 1) + 1 <= 2", ["x"], "comparison cannot be used inside arithmetic", 1),
    ("x < (y > 1)", ["x", "y"], "inside arithmetic", 5),
    ("abs(x)*y <= 1", ["x", "y"], "abs() cannot be used inside a product", 0),
    ("1 + abs(abs(x) - 1) <= 1", ["x"], "inside another abs()", 8),
    ("abs(x)**2 <= 1", ["x"], "inside a power", 0),
    ("abs(x, 1) <= 1", ["x"], "abs() takes 1 argument", 0),
    ("abs(x)+abs(y)+abs(x-y)+abs(x+y)+abs(x-2*y) <= 1", ["x", "y"], "too many abs()", 32),
    ("x <= 1 and x - x <= 1", ["x"], "does not depend on the state", 11),
    ("2*(x + 1) <= 2*x + 5", ["x"], "state variables cancel out", 0),
    ("x <= pi", ["x"], "named constant 'pi'", 5),
    ("1e400*x <= 1", ["x"], "too large for double precision", 0),
    ("x <= 1 y", ["x", "y"], "unexpected 'y'", 7),
    ("x <= 1)", ["x"], "unexpected ')'", 6),
    ("(x <= 1", ["x"], "expected ')'", 7),
    ("x <=", ["x"], "ends too early", 4),
    ("x ^ 2 <= 1", ["x"], "use '**'", 2),
    ("x <= 1 && y <= 1", ["x", "y"], "use 'and'", 7),
    ("x $ 1", ["x"], "unexpected character", 2),
]


@pytest.mark.parametrize("text,names,fragment,pos", INVALID, ids=[v[0] or "<empty>" for v in INVALID])
def test_invalid_corpus(text, names, fragment, pos):
    with pytest.raises(SpecError) as info:
        parse(text, names)
    err = info.value
    assert fragment in str(err)
    assert err.position == pos, str(err)
    assert err.text == text
    assert str(err).splitlines()[-1] == "  " + " " * pos + "^"


@pytest.mark.parametrize("names,fragment", [
    ([], "at least one"),
    (["x", "x"], "duplicate"),
    (["x", "2y"], "invalid state variable name"),
    (["and"], "invalid state variable name"),
    ("xy", "sequence of strings"),
    (3, "sequence of strings"),
    (["x", 3], "invalid state variable name"),
])
def test_invalid_names(names, fragment):
    with pytest.raises(SpecError, match=fragment):
        parse("x <= 1", names)


def test_names_from_any_sequence():
    assert parse("x <= 1", np.array(["x", "y"])).names == ("x", "y")
    assert parse("x <= 1", ("x",)).names == ("x",)


def test_non_string_text():
    with pytest.raises(SpecError, match="must be a string"):
        parse(3, ["x"])  # type: ignore[arg-type]


# ------------------------------------------------------------------ limits: no input reaches a recursion limit
from velm.expr import MAX_NESTING  # noqa: E402
from velm.spec.parser import MAX_ATOMS, MAX_FORMULA_LENGTH  # noqa: E402

DEEP = {
    "parentheses": lambda k: "(" * k + "x <= 1" + ")" * k,
    "not": lambda k: "not " * k + "x <= 1",
    "signs": lambda k: "-" * k + "x <= 1",
    "abs": lambda k: "abs(" * k + "x" + ")" * k + " <= 1",
    "exponents": lambda k: "x" + "**1" * k + " <= 1",
    "calls": lambda k: "max(" * k + "x" + ", 1)" * k + " <= 1",
}


@pytest.mark.parametrize("kind", sorted(DEEP))
def test_nesting_limit_is_a_spec_error(kind):
    for depth in (MAX_NESTING + 1, 1000):
        with pytest.raises(SpecError, match="nested too deeply"):
            parse(DEEP[kind](depth), ["x"])
    with pytest.raises(SpecError, match="too long"):
        parse(DEEP[kind](12_000), ["x"])
    with pytest.raises(SpecError) as err:  # a long text is shown as a window around the position
        parse(DEEP[kind](1000), ["x"])
    assert len(str(err.value)) < 400 and err.value.position >= MAX_NESTING


def test_nesting_at_the_limit_parses_with_most_of_the_stack_in_use():
    """The deepest accepted formula needs under 400 Python frames: a caller may already use 600."""
    import sys

    def call_at_depth(n, fn):
        return fn() if n == 0 else call_at_depth(n - 1, fn)

    old = sys.getrecursionlimit()
    sys.setrecursionlimit(1000)
    try:
        spec = call_at_depth(600, lambda: parse(DEEP["parentheses"](MAX_NESTING), ["x"]))
        assert spec.holds([1.0]) and not spec.holds([1.5])
        call_at_depth(600, lambda: parse(DEEP["not"](MAX_NESTING - 1), ["x"]))
    finally:
        sys.setrecursionlimit(old)


def test_long_chains_need_no_recursion():
    # a chain is a loop, not a nesting: 2000 terms are fine, and cancellation is still found
    spec = parse(" + ".join(["x"] * 2000) + " <= 2000", ["x"])
    assert spec.atoms[0].coeffs[0] == 2000.0
    with pytest.raises(SpecError, match="too long"):
        parse("x" + " + x" * MAX_FORMULA_LENGTH + " <= 1", ["x"])
    with pytest.raises(SpecError, match="degree is too large"):
        parse("*".join(["x"] * 100) + " <= 1", ["x"])
    with pytest.raises(SpecError, match="too many terms"):
        parse("(x + y + 1)**30 * (x - y + 2)**30 <= 1", ["x", "y"])
    with pytest.raises(SpecError, match="too many distinct comparisons"):
        # each comparison with four abs terms expands into 16 atoms
        many = " and ".join(f"abs(x-{k})+abs(y-{k})+abs(x+y-{k})+abs(x-y-{k})<={k}" for k in range(1, MAX_ATOMS // 8))
        parse(many, ["x", "y"])


@pytest.mark.parametrize("text,fragment", [
    ("x <= " + "1" * 500, "at most 400 digits"),
    ("x <= 1e999999999", "exponent of this number is out of range"),
    ("x <= 1e401", "out of range"),
    ("x <= 2**100000", "too large"),
    ("x <= 9**9**9", "too large"),
    ("x <= (3/2)**64**64", "too large"),
])
def test_huge_numbers_are_refused_quickly(text, fragment):
    import time

    t0 = time.perf_counter()
    with pytest.raises(SpecError, match=fragment):
        parse(text, ["x"])
    assert time.perf_counter() - t0 < 10.0  # a hang guard: evaluating these would not end
