"""velm.bench.gym_models on a small budget: MountainCarContinuous-v0, sparse backend, 3 fitting episodes."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from velm.bench.gym_models import CASES, COLUMNS, format_expressions, format_rows, gym_card, gym_model_rows
from velm.benchmarks import collect
from velm.errors import ConfigError

CAR = "MountainCarContinuous-v0"


@pytest.fixture(scope="module")
def rows():
    return gym_model_rows([CAR], ["sparse"], fit_episodes=3, test_episodes=2, seed=0)


def _numbers(row):
    for key in COLUMNS:
        value = row[key]
        if isinstance(value, (list, tuple)):
            yield from value
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield value


def test_rows_have_the_documented_columns_and_finite_numbers(rows):
    assert len(rows) == 1
    r = rows[0]
    assert set(r) == set(COLUMNS) | {"model"}
    assert (r["env"], r["variant"], r["backend"], r["learn_seed"]) == (CAR, "sparse", "sparse", 0)
    assert r["n_fit"] == 3 * 999 and r["n_test_in"] > 1000 and r["n_test_out"] > 50
    for key in ("nrmse_holdout", "nrmse_in", "nrmse_out", "eps", "outside_out_per_dim", "terms"):
        assert len(r[key]) == 2, key
    assert all(math.isfinite(x) for x in _numbers(r))
    assert 0 < r["delta_M"] < 1 and all(e > 0 for e in r["eps"]) and r["size"] > 0
    assert 0.0 <= r["inside_out"] <= 1.0
    n_outside = round((1 - r["inside_out"]) * r["n_test_out"])
    assert max(r["outside_out_per_dim"]) <= n_outside <= sum(r["outside_out_per_dim"])


def test_eps_covers_fresh_in_distribution_transitions(rows):
    r = rows[0]
    assert r["inside_in"] >= 0.9
    assert max(r["nrmse_in"]) < 1e-2
    # the share is the direct count |s' - f(s, a)| <= eps on the usable fresh rows (recomputed here)
    env = gym.make(CAR)
    card = gym_card(env, CASES[CAR])
    fresh = collect(env, 2, seed=1000)
    keep = ~np.any((fresh.next_states <= card.state_clip_low) | (fresh.next_states >= card.state_clip_high), axis=1)
    m = r["model"]
    residual = np.abs(fresh.next_states[keep] - m.predict(fresh.states[keep], fresh.actions[keep]))
    inside = np.all(residual <= m.eps, axis=1)
    assert inside.size == r["n_test_in"]
    assert inside.mean() == pytest.approx(r["inside_in"])


def test_pumping_policy_leaves_the_random_data(rows):
    """The out-of-distribution set really is: the bang-bang policy reaches the goal (position >= 0.45),
    which the random-policy data near the valley bottom never does."""
    env = gym.make(CAR)
    fit = collect(env, 3, seed=0)
    pumped = collect(env, 1, seed=2000, policy=CASES[CAR].ood_policy)
    assert pumped.next_states[:, 0].max() >= 0.45 > fit.next_states[:, 0].max()
    assert len(pumped) < 999  # terminated at the goal


def test_tables_and_expressions_print(rows):
    text = format_rows(rows)
    assert "inside F out" in text and "held-out NRMSE per dim" in text and "MountainCarC" in text
    assert text.count("\n| MountainCarC | sparse | 0 |") == 2
    expr = format_expressions(rows, width=60)
    assert "position' = " in expr and "velocity' = " in expr and "±" in expr


def test_unknown_environment_or_variant_is_refused():
    with pytest.raises(ConfigError, match="Pendulum-v1"):
        gym_model_rows(["CartPole-v1"], ["sparse"])
    with pytest.raises(ConfigError, match="operon-medium"):
        gym_model_rows([CAR], ["pysr"])
