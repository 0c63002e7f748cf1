"""Property tests of velm.spec on random formulas (hypothesis), against an exact oracle written here.

Formulas are generated as a small tree that is both rendered to text and evaluated exactly with Fractions
(truth and the loss of Definition 3 on the negation normal form), independently of velm.spec. On the
dyadic grid used for states and constants every double operation is exact, so there the library must agree
with the oracle to the last bit, boundaries (g == 0, strict or not) included.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from velm.errors import SpecError
from velm.spec import STRICT_ZERO_LOSS, parse

NAMES = ["x", "y", "z"]
TINY = Fraction(STRICT_ZERO_LOSS)
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ------------------------------------------------------------------------------ expression trees
quarter = st.integers(-16, 16).map(lambda k: Fraction(k, 4))
coef = st.sampled_from([Fraction(c) for c in ("-3", "-2", "-1.5", "-1", "-0.5", "0.25", "0.5", "1", "2", "3")])
var = st.sampled_from(NAMES).map(lambda n: ("var", n))


def num(value: Fraction):
    return ("num", value)


lin = st.tuples(st.lists(st.tuples(coef, var), min_size=1, max_size=3), quarter).map(
    lambda t: ("add", [("mul", num(c), v) for c, v in t[0]] + [num(t[1])])
)
mono = st.one_of(
    var,
    var,
    st.tuples(var, var).map(lambda t: ("mul", t[0], t[1])),
    var.map(lambda v: ("pow", v, 2)),
    var.map(lambda v: ("pow", v, 3)),
    lin.map(lambda e: ("pow", e, 2)),
)
var_term = st.one_of(
    st.tuples(coef, mono).map(lambda t: ("mul", num(t[0]), t[1])),
    st.tuples(coef, lin).map(lambda t: ("mul", num(t[0]), ("abs", t[1]))),
    lin,
    mono.map(lambda m: ("neg", m)),
    st.tuples(mono, st.sampled_from([2, 4])).map(lambda t: ("div", t[0], t[1])),
)
any_term = st.one_of(var_term, quarter.map(num))
var_side = st.tuples(var_term, st.lists(any_term, max_size=1)).map(lambda t: ("add", [t[0], *t[1]]))
end_side = st.one_of(var_side, quarter.map(lambda q: ("add", [num(q)])))
op = st.sampled_from(["<=", "<", ">=", ">"])


@st.composite
def comparison(draw):
    if draw(st.booleans()):
        sides = [draw(var_side), draw(end_side)]
        if draw(st.booleans()):
            sides.reverse()
    else:
        sides = [draw(end_side), draw(var_side), draw(end_side)]
    return ("cmp", sides, [draw(op) for _ in range(len(sides) - 1)])


formula = st.recursive(
    comparison(),
    lambda kids: st.one_of(
        st.lists(kids, min_size=2, max_size=3).map(lambda fs: ("and", fs)),
        st.lists(kids, min_size=2, max_size=3).map(lambda fs: ("or", fs)),
        kids.map(lambda f: ("not", f)),
    ),
    max_leaves=4,
)


def render(e) -> str:
    kind = e[0]
    if kind == "num":
        return f"({float(e[1])!r})" if e[1] < 0 else repr(float(e[1]))
    if kind == "var":
        return e[1]
    if kind == "add":
        return "(" + " + ".join(render(t) for t in e[1]) + ")"
    if kind == "mul":
        return f"({render(e[1])} * {render(e[2])})"
    if kind == "pow":
        return f"({render(e[1])})**{e[2]}"
    if kind == "abs":
        return f"abs({render(e[1])})"
    if kind == "neg":
        return f"(-{render(e[1])})"
    if kind == "div":
        return f"({render(e[1])} / {e[2]})"
    if kind == "cmp":
        out = render(e[1][0])
        for o, s in zip(e[2], e[1][1:]):
            out += f" {o} {render(s)}"
        return out
    if kind in ("and", "or"):
        return "(" + f" {kind} ".join(render(f) for f in e[1]) + ")"
    return f"not ({render(e[1])})"


def value(e, env) -> Fraction:
    kind = e[0]
    if kind == "num":
        return e[1]
    if kind == "var":
        return env[e[1]]
    if kind == "add":
        return sum((value(t, env) for t in e[1]), Fraction(0))
    if kind == "mul":
        return value(e[1], env) * value(e[2], env)
    if kind == "pow":
        return value(e[1], env) ** e[2]
    if kind == "abs":
        return abs(value(e[1], env))
    if kind == "neg":
        return -value(e[1], env)
    return value(e[1], env) / e[2]


_CMP = {"<=": lambda a, b: a <= b, "<": lambda a, b: a < b, ">=": lambda a, b: a >= b, ">": lambda a, b: a > b}
_NEG = {"<=": ">", "<": ">=", ">=": "<", ">": "<="}


def truth(f, env) -> bool:
    kind = f[0]
    if kind == "cmp":
        vals = [value(s, env) for s in f[1]]
        return all(_CMP[o](vals[k], vals[k + 1]) for k, o in enumerate(f[2]))
    if kind == "and":
        return all(truth(g, env) for g in f[1])
    if kind == "or":
        return any(truth(g, env) for g in f[1])
    return not truth(f[1], env)


def oracle_loss(f, env, negate: bool = False) -> Fraction:
    """Definition 3 on the negation normal form, exactly (strict atoms at g == 0 cost TINY)."""
    kind = f[0]
    if kind == "cmp":
        vals = [value(s, env) for s in f[1]]
        parts = []
        for k, o in enumerate(f[2]):
            o = _NEG[o] if negate else o
            g = vals[k] - vals[k + 1] if o in ("<=", "<") else vals[k + 1] - vals[k]
            loss = max(g, Fraction(0))
            if o in ("<", ">") and g == 0:
                loss = TINY
            parts.append(loss)
        return min(parts) if negate else max(parts)
    if kind == "not":
        return oracle_loss(f[1], env, not negate)
    parts = [oracle_loss(g, env, negate) for g in f[1]]
    conj = (kind == "and") != negate
    return max(parts) if conj else min(parts)


def parse_or_skip(f):
    text = render(f)
    try:
        return parse(text, NAMES)
    except SpecError as err:  # a generated side may cancel, e.g. "x <= x"; nothing else may fail
        assert "state variables cancel out" in str(err), text
        assume(False)


grid_state = st.tuples(quarter, quarter, quarter)
float_coord = st.one_of(
    quarter.map(float),
    st.floats(-10, 10, allow_nan=False),
    st.sampled_from([np.inf, -np.inf, np.nan, 0.0, -0.0, 1e-310, -1e-310, 1e300]),
)


def env_of(state) -> dict[str, Fraction]:
    return {n: Fraction(v) for n, v in zip(NAMES, state)}


# ------------------------------------------------------------------------------------ properties
@SETTINGS
@given(formula, st.lists(grid_state, min_size=1, max_size=8))
def test_matches_exact_oracle_on_the_grid(f, states):
    spec = parse_or_skip(f)
    S = np.array(states, dtype=float)
    holds = spec.holds(S)
    loss = spec.loss(S)
    for k, s in enumerate(states):
        env = env_of(s)
        assert bool(holds[k]) == truth(f, env), (render(f), s)
        assert Fraction(float(loss[k])) == oracle_loss(f, env), (render(f), s)
    np.testing.assert_array_equal(loss == 0, holds)


@SETTINGS
@given(formula, st.lists(st.tuples(float_coord, float_coord, float_coord), min_size=1, max_size=8))
def test_loss_is_zero_exactly_when_holds(f, states):
    spec = parse_or_skip(f)
    S = np.array(states, dtype=float)
    loss = spec.loss(S)
    assert not np.any(np.isnan(loss)) and np.all(loss >= 0)
    np.testing.assert_array_equal(loss == 0, spec.holds(S))


@st.composite
def box_and_points(draw):
    a, b = draw(grid_state), draw(grid_state)
    lo = np.minimum(np.array(a, float), np.array(b, float))
    hi = np.maximum(np.array(a, float), np.array(b, float))
    corners = np.array([[lo[i] if (c >> i) & 1 == 0 else hi[i] for i in range(3)] for c in range(8)])
    ts = np.array(draw(st.lists(st.tuples(*[st.floats(0, 1)] * 3), min_size=1, max_size=6)))
    inside = np.clip(lo + ts * (hi - lo), lo, hi)
    grid_inside = np.array([[draw(st.sampled_from(np.arange(lo[i], hi[i] + 0.125, 0.25).tolist())) for i in range(3)]
                            for _ in range(3)])
    return lo, hi, corners, np.concatenate([inside, grid_inside])


@SETTINGS
@given(formula, box_and_points())
def test_box_loss_bounds_every_point_of_the_box(f, box):
    spec = parse_or_skip(f)
    lo, hi, corners, inside = box
    bound = spec.box_loss(lo, hi)
    points = np.concatenate([corners, inside])
    assert np.all(bound >= spec.loss(points)), (render(f), lo, hi)
    # and the exact (real-number) loss at the corners and grid points
    exact = max(oracle_loss(f, env_of(p)) for p in np.concatenate([corners, inside[-3:]]))
    assert Fraction(float(bound)) >= exact
    # batched boxes give the same bounds as one at a time
    batch = spec.box_loss(np.stack([lo, lo]), np.stack([hi, hi]))
    np.testing.assert_array_equal(batch, [bound, bound])


@SETTINGS
@given(formula, grid_state)
def test_degenerate_box_equals_point_loss_on_the_grid(f, s):
    spec = parse_or_skip(f)
    S = np.array(s, dtype=float)
    assert spec.box_loss(S, S) == spec.loss(S), render(f)  # exact arithmetic: no widening at all


@SETTINGS
@given(formula, st.tuples(*[st.floats(-8, 8, allow_nan=False)] * 3))
def test_degenerate_box_bounds_point_loss_tightly(f, s):
    spec = parse_or_skip(f)
    S = np.array(s, dtype=float)
    point, bound = spec.loss(S), spec.box_loss(S, S)
    assert bound >= point
    assert bound <= point + 1e-9 * (1 + np.max(np.abs(spec.g_values(S)))), render(f)


@SETTINGS
@given(formula, st.lists(grid_state, min_size=1, max_size=6))
def test_normal_form_text_parses_back(f, states):
    spec = parse_or_skip(f)
    again = parse(str(spec), NAMES)
    assert [(a.expr, a.strict) for a in again.atoms] == [(a.expr, a.strict) for a in spec.atoms]
    S = np.array(states, dtype=float)
    np.testing.assert_array_equal(again.holds(S), spec.holds(S))
    np.testing.assert_array_equal(again.loss(S), spec.loss(S))
