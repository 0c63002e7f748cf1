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
