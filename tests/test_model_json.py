"""Learned models survive a JSON round trip with identical predictions; bad files give clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from velm.benchmarks import card, collect, make
from velm.errors import ModelError
from velm.model import SymbolicModel, learn


@pytest.mark.parametrize("name", ["cartpole", "acc", "lalo"])
def test_round_trip_identical_predictions(name):
    c = card(name)
    m = learn(collect(make(name), 4, seed=0), c, seed=1)
    back = SymbolicModel.from_json(m.to_json())
    fresh = collect(make(name), 2, seed=99)
    assert np.array_equal(m.predict(fresh.states, fresh.actions), back.predict(fresh.states, fresh.actions))
    assert np.array_equal(m.eps, back.eps)
    assert back.delta == m.delta and back.confidence == m.confidence
    assert back.meta == json.loads(json.dumps(m.meta))
    assert [e == b for e, b in zip(m.exprs, back.exprs)] == [True] * m.n_state
    # and a second trip changes nothing
    assert SymbolicModel.from_json(back.to_json()).to_json() == back.to_json()


def test_operon_model_round_trip():
    from velm.model import LearnConfig, OperonConfig

    cfg = LearnConfig(operon=OperonConfig(population_size=100, generations=10, max_length=20, time_limit=2.0))
    m = learn(collect(make("pendulum"), 4, seed=0), card("pendulum"), backend="operon", config=cfg)
    back = SymbolicModel.from_json(m.to_json())
    S = np.random.default_rng(0).uniform(-0.5, 0.5, (200, 2))
    A = np.random.default_rng(1).uniform(-1, 1, (200, 1))
    assert np.array_equal(m.predict(S, A), back.predict(S, A))


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        ('{"format": "something else"}', "not a velm model file"),
        ('{"format": "velm.SymbolicModel/1", "state_names": ["x"], "action_names": ["u"], "eps": [0]}', "exprs"),
        (
            '{"format": "velm.SymbolicModel/1", "state_names": ["x"], "action_names": ["u"], '
            '"exprs": ["__import__(\'os\').system(\'true\')"], "eps": [0]}',
            "unreadable expression",
        ),
        (
            '{"format": "velm.SymbolicModel/1", "state_names": ["x"], "action_names": ["u"], '
            '"exprs": ["x + y"], "eps": [0]}',
            "y",
        ),
        (
            '{"format": "velm.SymbolicModel/1", "state_names": ["x"], "action_names": ["u"], '
            '"exprs": ["x + u"], "eps": [-1]}',
            "eps",
        ),
    ],
)
def test_malformed_json_is_a_clear_error(text, match):
    with pytest.raises(ModelError, match=match):
        SymbolicModel.from_json(text)


# ------------------------------------------------------------------ every field checked, in code and in files
from velm.errors import ConfigError, ExpressionError, VelmError  # noqa: E402
from velm.control.linear import TimeVaryingLinear  # noqa: E402

_GOOD = {"format": "velm.SymbolicModel/1", "state_names": ["x"], "action_names": ["u"], "exprs": ["x + u"],
         "eps": [0.1], "delta": 0.01, "confidence": 0.99, "meta": {}}


@pytest.mark.parametrize("field,value,match", [
    ("state_names", "x", "state_names"),
    ("state_names", [], "state_names"),
    ("state_names", [1], "state_names"),
    ("state_names", ["not"], "state_names"),
    ("state_names", ["x y"], "state_names"),
    ("action_names", {"u": 1}, "action_names"),
    ("action_names", ["x"], "distinct"),
    ("exprs", "x + u", "exprs"),
    ("exprs", [1.5], "exprs"),
    ("exprs", ["x", "u"], "one next-state expression"),
    ("exprs", ["x/0"], "division by the constant zero"),
    ("exprs", ["x + log(0)"], "not finite"),
    ("exprs", ["(" * 200 + "x" + ")" * 200], "nested too deeply"),
    ("eps", [float("nan")], "eps"),
    ("eps", "abc", "eps"),
    ("eps", [0.1, 0.2], "eps"),
    ("eps", [[0.1]], "eps"),
    ("eps", None, "eps"),
    ("delta", 2.0, "delta"),
    ("delta", "small", "delta"),
    ("confidence", -0.5, "confidence"),
    ("confidence", True, "confidence"),
    ("meta", [1, 2], "meta"),
    ("delta", 10**400, "delta"),
    ("eps", [10**400], "eps"),
])
def test_every_model_field_is_checked(field, value, match):
    with pytest.raises(ModelError, match=match):
        SymbolicModel.from_dict({**_GOOD, field: value})


@pytest.mark.parametrize("kwargs,error,match", [
    ({"eps": float("inf")}, ModelError, "eps"),
    ({"eps": -1e-3}, ModelError, "eps"),
    ({"eps": [0.1, 0.2, 0.3]}, ModelError, "eps"),
    ({"exprs": [float("nan")]}, ExpressionError, "not finite"),
    ({"exprs": [object()]}, ExpressionError, "expected a string"),
    ({"exprs": ["x <= 1"]}, ExpressionError, "not allowed"),
    ({"delta": float("nan")}, ModelError, "delta"),
    ({"state_names": ("x", "x")}, ModelError, "distinct"),
])
def test_constructor_checks(kwargs, error, match):
    args = {"state_names": ["x"], "action_names": ["u"], "exprs": ["x + u"], "eps": 0.0, **kwargs}
    with pytest.raises(error, match=match):
        SymbolicModel(**args)


def test_binary_and_deep_model_files():
    for text in (b"\xff\xfe\x00", b"[" * 10_000, '{"a": ' * 100, '{"eps": ' + "1" * 5000 + "}", 5):
        with pytest.raises(ModelError):
            SymbolicModel.from_json(text)


_CTRL = {"format": "velm.TimeVaryingLinear/1", "K": [[[1.0, 0.5]]], "b": [[0.0]], "low": [-1.0], "high": [1.0]}


@pytest.mark.parametrize("field,value,match", [
    ("K", [[[float("nan"), 0.5]]], "K"),
    ("K", [[[1e309, 0.5]]], "K"),
    ("K", [[1.0, 0.5]], "K must have shape"),
    ("K", [[[1.0, 0.5], [1.0]]], "K must be an array"),
    ("K", "abc", "K must be an array"),
    ("K", [], "K must have shape"),
    ("b", [[float("inf")]], "b:"),
    ("b", [0.0, 1.0], "b must have shape"),
    ("b", None, "b must"),
    ("low", [2.0], "inverted"),
    ("low", [float("nan")], "low"),
    ("high", [1.0, 2.0], "high"),
    ("high", "x", "high"),
    ("K", [[[10**400, 0.5]]], "K must be an array"),
])
def test_every_controller_field_is_checked(field, value, match):
    d = {**_CTRL, field: value}
    with pytest.raises(ConfigError, match=match):
        TimeVaryingLinear.from_dict(d)


def test_controller_files(tmp_path):
    import json as _json

    good = TimeVaryingLinear.from_dict(_CTRL)
    good.save(tmp_path / "c.json")
    assert np.array_equal(TimeVaryingLinear.load(tmp_path / "c.json").K, good.K)
    for name, content in (("missing.json", None), ("bin.json", b"\x89PNG\x00\xff"), ("trunc.json", b'{"format": "velm'),
                          ("deep.json", b"[" * 5000), ("list.json", b"[1]"),
                          ("nokey.json", _json.dumps({"format": "velm.TimeVaryingLinear/1"}).encode())):
        p = tmp_path / name
        if content is not None:
            p.write_bytes(content)
        with pytest.raises(ConfigError, match=name):
            TimeVaryingLinear.load(p)
    with pytest.raises(ConfigError, match="horizon"):
        TimeVaryingLinear.constant([[1.0]], 0, -1, 1)
    with pytest.raises(ConfigError, match="K must have shape"):
        TimeVaryingLinear.constant([1.0], 3, -1, 1)
    assert issubclass(ConfigError, VelmError)


def test_conditional_models_round_trip():
    """where/min/and/or/not/== print in the parser's grammar (sympy's Piecewise and & | ~ do not parse)."""
    m = SymbolicModel(["x"], ["a", "b"], ["where(x <= 0 and not (a > 1 or b == 2), x + a, x - b) + tanh(x)*min(a, b)",
                                          "where(x < 1, where(x < 0, -x, x), 1)"][:1], [0.0])
    back = SymbolicModel.from_json(m.to_json())
    assert back.exprs == m.exprs
    S = np.random.default_rng(0).normal(size=(200, 1))
    A = np.random.default_rng(1).normal(size=(200, 2))
    A[:20, 1] = 2.0
    assert np.array_equal(m.predict(S, A), back.predict(S, A))
    nested = SymbolicModel(["x"], [], ["where(x < 1, where(x < 0, -x, x), 1)"], 0.0)
    assert SymbolicModel.from_json(nested.to_json()).exprs == nested.exprs
