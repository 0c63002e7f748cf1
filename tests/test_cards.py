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
    ("dynamics", _DELETE, "field 'dynamics': is required"),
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
