"""Benchmark cards: a user's own card becomes an environment; every kind of bad card is a clear error."""

from __future__ import annotations

import copy
import json
import textwrap

import numpy as np
import pytest
import yaml

from velm.benchmarks import card, card_from_dict, load_card, make, names
from velm.errors import CardError

USER_CARD = textwrap.dedent(
    """
    name: damped_oscillator
    description: A damped spring-mass system pushed by a bounded force; keep the mass near the origin.
    state: [p, q]
    action: {names: [f], low: [-2.0], high: [2.0]}
    dt: 0.05
    horizon: 40
    initial: {p: [-0.2, 0.2], q: [0.0, 0.1]}
    constants: {k: 4.0, c: 0.5}
    define:
      acc: -k*p - c*q + f
    noise:
      n: {kind: uniform, scale: 0.01}
    dynamics:
      p: p + dt*q
      q: q + dt*acc + n*dt
    state_clip: {low: [-3, -3], high: [3, 3]}
    safe: -1 <= p <= 1 and abs(q) <= 2
    reward: -(p**2) - 0.1*f**2 - 5*cost
    """
)


def test_user_card_round_trips_into_working_env(tmp_path):
    path = tmp_path / "osc.yaml"
    path.write_text(USER_CARD)
    c = load_card(path)
    assert c.state_names == ("p", "q") and c.horizon == 40
    env = make(str(path))
    s, _ = env.reset(seed=0)
    total = 0.0
    for t in range(40):
        s, r, term, trunc, info = env.step([0.5])
        total += r
        assert np.all(np.abs(s) <= 3) and "cost" in info
    assert trunc
    # the same card written back to YAML, TOML-free JSON, and read again gives the same dynamics
    again = card_from_dict(yaml.safe_load(c.to_yaml()))
    (tmp_path / "osc.json").write_text(json.dumps(c.to_dict()))
    from_json = load_card(tmp_path / "osc.json")
    S = np.random.default_rng(0).normal(size=(10, 2))
    A = np.random.default_rng(1).normal(size=(10, 1))
    for other in (again, from_json):
        np.testing.assert_array_equal(other.true_model().predict(S, A), c.true_model().predict(S, A))
    # by hand: p' = p + 0.05 q; q' = q + 0.05 (-4 p - 0.5 q + f) (+ noise)
    pred = c.true_model().predict(np.array([0.1, 0.2]), np.array([1.0]))
    assert pred == pytest.approx([0.11, 0.2 + 0.05 * (-0.4 - 0.1 + 1.0)])


def test_toml_card(tmp_path):
    path = tmp_path / "line.toml"
    path.write_text(textwrap.dedent(
        """
        name = "line"
        state = ["x"]
        dt = 0.1
        horizon = 3
        dynamics = { x = "x + dt*u" }
        safe = "x <= 1"
        reward = "-x**2"
        [action]
        names = ["u"]
        low = [-1.0]
        high = [1.0]
        [initial]
        x = [0.0, 0.0]
        """
    ))
    env = make(path)
    env.reset(seed=0)
    s, r, *_ = env.step([1.0])
    assert s == pytest.approx([0.1]) and r == pytest.approx(-0.01)


def _base() -> dict:
    return yaml.safe_load(USER_CARD)


def _with(path: str, value):
    d = _base()
    keys = path.split(".")
    target = d
    for k in keys[:-1]:
        target = target[k]
    if value is _DELETE:
        del target[keys[-1]]
    else:
        target[keys[-1]] = value
    return d


_DELETE = object()

BAD_CARDS = [
    # (field path, bad value, fragment of the message)
    ("colour", "blue", "unknown field(s) colour"),
    ("dynamics", _DELETE, "a problem card without dynamics cannot have them"),
    ("state", ["p", "p"], "names repeat"),
    ("state", ["p", "2q"], "not a usable name"),
    ("state", ["p", "cost"], "not a usable name"),
    ("action.low", [-1.0, -1.0], "list of 1 numbers"),
    ("action.high", [-5.0], "inverted bounds"),
    ("dt", 0.0, "must be positive"),
    ("dt", "fast", "expected a number"),
    ("dt", float("nan"), "finite"),
    ("horizon", 2.5, "positive integer"),
    ("initial.p", [0.3, 0.1], "empty (inverted) interval"),
    ("initial.p", [0.0, float("inf")], "finite"),
    ("initial", {"p": [0, 1]}, "missing ['q']"),
    ("initial.p", [0.0], "expected [low, high]"),
    ("dynamics.q", "q + dt*(", "dynamics.q"),
    ("dynamics.q", "q + dt*zeta", "unknown name 'zeta'"),
    ("dynamics.q", "q + foo(p)", "unknown function 'foo'"),
    ("dynamics.q", "q + p^2", "use '**'"),
    ("dynamics", {"p": "p"}, "missing ['q']"),
    ("noise.n", {"kind": "cauchy", "scale": 1.0}, "'normal' or 'uniform'"),
    ("noise.n", {"kind": "normal", "scale": -1.0}, "non-negative"),
    ("state_clip", {"low": -0.1, "high": 0.1}, "initial box must lie inside"),
    ("safe", "p <= ", "field 'safe'"),
    ("safe", "r <= 1", "unknown name"),
    ("reward", "-(p**2) + bogus", "field 'reward'"),
    ("constants.k", "four", "constants.k"),
]


@pytest.mark.parametrize("path,value,fragment", BAD_CARDS, ids=[f"{p}:{f}" for p, _, f in BAD_CARDS])
def test_bad_cards_give_clear_errors(path, value, fragment):
    with pytest.raises(CardError) as exc:
        card_from_dict(_with(path, value), source="my_card.yaml")
    msg = str(exc.value)
    assert fragment in msg
    assert msg.startswith("my_card.yaml")


def test_bad_files(tmp_path):
    with pytest.raises(CardError, match="no such card file"):
        load_card(tmp_path / "missing.yaml")
    p = tmp_path / "broken.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(CardError, match="cannot be read"):
        load_card(p)
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(CardError, match="mapping"):
        load_card(p)
    p = tmp_path / "card.txt"
    p.write_text(USER_CARD)
    with pytest.raises(CardError, match="unknown card format"):
        load_card(p)


def test_builtin_cards_reload_identically():
    for name in names():
        c = card(name)
        again = card_from_dict(copy.deepcopy(c.to_dict()))
        assert [str(e) for e in again.dynamics_exprs()] == [str(e) for e in c.dynamics_exprs()]
        assert again.spec == c.spec and again.horizon == c.horizon


def test_constants_are_exact_rationals():
    """0.02 in a card is the rational 1/50: the verifier encloses it, the simulator rounds it once."""
    import sympy

    e = card("pendulum").dynamics_exprs()[0]
    assert any(isinstance(a, sympy.Rational) and a == sympy.Rational(1, 50) for a in e.atoms(sympy.Rational))


# ------------------------------------------------------------------ hostile cards: clear errors, quickly
import time  # noqa: E402

from velm.benchmarks.card import MAX_HORIZON  # noqa: E402

HOSTILE = [
    ("name", "../escaped", "expected a simple name"),
    ("name", "a/b", "expected a simple name"),
    ("name", "", "expected a simple name"),
    ("name", "x" * 65, "expected a simple name"),
    ("name", 7, "expected a simple name"),
    ("horizon", 1_000_000_000, f"at most {MAX_HORIZON}"),
    ("horizon", True, "positive integer"),
    ("horizon", 0, "positive integer"),
    ("dynamics.q", "q + 9**9**9", "too large"),
    ("dynamics.q", "q + p**100000", "too large"),
    ("dynamics.q", "q + 2**(10**9/3)", "too large"),
    ("dynamics.q", "q + 1e999999999", "out of range"),
    ("dynamics.q", "q + " + "1" * 5000, "at most 400 digits"),
    ("dynamics.q", "q + p/(k - 4)", "dynamics.q"),  # k = 4: a constant division by zero (zoo)
    ("dynamics.q", "q + log(k - 4)", "not finite"),
    ("dynamics.q", "q + sqrt(c - 1)", "not real"),
    ("dynamics.q", "(" * 100 + "q" + ")" * 100, "nested too deeply"),
    ("dynamics.q", "q" + " + p" * 5000, "too long"),
    ("dynamics.q", ["q"], "expected an expression string"),
    ("dynamics.q", True, "expected an expression string"),
    ("dynamics.q", float("nan"), "finite"),
    ("define.acc", {"a": 1}, "expected an expression string"),
    ("define.acc", "1/(c - 0.5)", "define.acc"),
    ("reward", "1/(k - 4)", "field 'reward'"),
    ("reward", ["x"], "expected an expression string"),
    ("reward", "min(sqrt(-dt), p)", "cannot be formed"),  # complex only once dt is substituted
    ("safe", "1 <= 0", "false in every state"),
    ("safe", "p <= 1 and 2 < 1", "false in every state"),
    ("safe", "p >= 5", "false at the centre"),
    ("safe", "p <= 0.1", "false at the corner"),
    ("safe", "p < 0.2", "false at the corner"),
    ("safe", 3, "expected a formula string"),
    ("dt", 10**400, "finite"),
    ("dt", [0.1], "expected a number"),
    ("constants.k", 10**400, "finite"),
    ("constants.k", None, "expected a number"),
    ("initial.p", ["0", 1], "expected a number"),
    ("initial.p", {"low": 0}, "expected [low, high]"),
    ("action", [1, 2], "expected a mapping"),
    ("action.names", "f", "non-empty list of names"),
    ("action.low", float("-inf"), "finite"),
    ("state", [f"s{i}" for i in range(65)], "at most 64 names"),
    ("noise.n", {"kind": ["normal"], "scale": 1.0}, "'normal' or 'uniform'"),
    ("noise.n", {"kind": "normal", "scale": float("nan")}, "finite"),
    ("noise.n", "normal", "expected {kind"),
    ("flags", {"far": 1}, "expected a condition string"),
    ("flags", [1], "expected a mapping"),
    ("state_clip", {"low": [-3, "a"], "high": 3}, "expected a number"),
    ("allow_unsafe_initial", "yes", "expected true or false"),
    ("description", 5, "expected a string"),
]


@pytest.mark.parametrize("path,value,fragment", HOSTILE, ids=[f"{p}:{f}" for p, _, f in HOSTILE])
def test_hostile_cards_are_card_errors_quickly(path, value, fragment):
    t0 = time.perf_counter()
    with pytest.raises(CardError) as exc:
        card_from_dict(_with(path, value), source="my_card.yaml")
    assert time.perf_counter() - t0 < 10.0  # a hang guard: refused at parse time, never evaluated
    msg = str(exc.value)
    assert fragment in msg, msg
    assert msg.startswith("my_card.yaml")


def test_non_string_keys_and_unknown_fields():
    d = _base()
    d[1] = "x"
    d[None] = "y"
    with pytest.raises(CardError, match="unknown field"):
        card_from_dict(d)


def test_initial_box_inside_the_safe_set_or_explicitly_allowed():
    d = _base()
    d["safe"] = "p <= 0.1"
    d["allow_unsafe_initial"] = True
    c = card_from_dict(d)  # allowed on request (as lalo does: its initial box lies in the unsafe box)
    assert c.allow_unsafe_initial and card_from_dict(c.to_dict()).allow_unsafe_initial
    d["safe"] = "1 <= 0"
    with pytest.raises(CardError, match="false in every state"):  # never allowed
        card_from_dict(d)
    # the boundary is decided exactly: 0.2 is the rational 1/5 in the card and in the formula
    d = _base()
    d["safe"] = "p <= 0.1 + 0.1"
    card_from_dict(d)


@pytest.mark.parametrize("content,fragment", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "not UTF-8 text"),
    (b"name: x\x00\n", "NUL"),
    (b"\xff\xfe" + "name: x".encode("utf-16-le"), "not UTF-8 text"),
    (b"name: [" * 200, "nested more than"),
    ("".join(" " * i + "k:\n" for i in range(1200)).encode(), ""),  # deep block nesting: any CardError
    (b"dt: 2020-13-45\n", "cannot be read"),
    (b"horizon: " + b"1" * 5000 + b"\n", "cannot be read"),
    (b"\t- : : [", "cannot be read"),
    (b"", "mapping"),
])
def test_bad_card_files_name_the_file(tmp_path, content, fragment):
    p = tmp_path / "bad.yaml"
    p.write_bytes(content)
    with pytest.raises(CardError) as exc:
        load_card(p)
    assert fragment in str(exc.value) and str(p) in str(exc.value)


def test_bad_card_files_in_other_formats(tmp_path):
    for suffix, content in ((".json", b'{"name": ' * 100), (".json", b'{"name": 1e999}'), (".toml", b"a = [" * 100),
                            (".toml", b"name = \n"), (".json", b'[1, 2')):
        p = tmp_path / f"bad{suffix}"
        p.write_bytes(content)
        with pytest.raises(CardError, match=str(p)):
            load_card(p)
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * 2_000_000)
    with pytest.raises(CardError, match="larger than"):
        load_card(big)


@pytest.mark.parametrize("path", ["a\x00b.yaml", "x" * 5000 + ".yaml", 5, None])
def test_unusable_paths_are_card_errors(path):
    with pytest.raises(CardError):
        load_card(path)


def test_unusable_names_for_resolve_card():
    from velm.benchmarks import resolve_card
    from velm.errors import UnknownBenchmarkError

    with pytest.raises(UnknownBenchmarkError):
        resolve_card("x" * 5000)
    with pytest.raises(CardError):
        resolve_card("a\x00b.yaml")
