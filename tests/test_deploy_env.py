"""Deploying a run on the user's own environment (a problem card): evaluate re-creates the environment from the
SPEC saved with the run, or takes it again, and replays the run's last epoch on it."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import pytest

from velm.benchmarks import card
from velm.deploy import evaluate, load
from velm.errors import ConfigError
from velm.train import train
from velm.train.userenv import resolve_env

ROOT = Path(__file__).resolve().parents[1]
SPEC = f"{ROOT / 'examples' / 'gym_envs.py'}:pendulum_angle"
CARD = str(ROOT / "examples" / "gym_pendulum_angle.yaml")

# as in test_byo_env.py: 4 random episodes of 40 steps, then one epoch of 2 shielded episodes
TINY = {
    "card.horizon": 40, "real_episodes": 6, "random_episodes": 4, "episodes_per_epoch": 2, "max_epochs": 1,
    "verify_retries": 0,
    "sac.steps_per_epoch": 300, "sac.eval_every": 150, "sac.learning_starts": 100, "sac.eval_episodes": 1,
    "polish.iterations": 20, "polish.eval_every": 10,
    "sac.batch_size": 64, "sac.net_arch": "16,16", "distill.max_iters": 2,
    "distill.rollouts": 10,
}


@pytest.fixture(scope="module")
def problem_run(tmp_path_factory) -> Path:
    return train(SPEC, problem=CARD, out=tmp_path_factory.mktemp("runs"), plots=False, **TINY).path


def test_a_problem_run_replays_its_last_epoch_on_the_saved_environment(problem_run):
    with open(problem_run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = [r for r in rows if r["epoch"] == rows[-1]["epoch"]]
    policy = load(problem_run)
    result = evaluate(policy)
    assert result.seeds == [int(r["seed"]) for r in last]
    if last[0]["phase"] == "shielded":     # the run's last epoch went through a shield: the same episodes again
        assert policy.shielded and result.replayed_epoch == int(last[0]["epoch"])
        assert [e.ret for e in result.episodes] == [float(r["return"]) for r in last]
        assert [e.interventions for e in result.episodes] == [int(r["interventions"]) for r in last]
        assert [e.unsafe_steps for e in result.episodes] == [int(r["unsafe_steps"]) for r in last] == [0] * len(last)
    # the environment given again (a SPEC, or a factory) is the same environment
    for env in (SPEC, lambda: resolve_env(SPEC)):
        again = evaluate(policy, env=env)
        assert [e.ret for e in again.episodes] == [e.ret for e in result.episodes]


def test_an_environment_given_as_an_object_must_be_given_again(problem_run):
    policy = load(problem_run)
    policy.config = replace(policy.config, env="")          # as a run trained on velm.train(env_object, ...)
    with pytest.raises(ConfigError, match="pass it again"):
        evaluate(policy, episodes=1)


def test_a_benchmark_run_takes_no_environment(problem_run):
    policy = load(problem_run)
    policy.card = card("pendulum")                          # as a run on a card with its own dynamics
    with pytest.raises(ConfigError, match="takes no env"):
        evaluate(policy, episodes=1, env=SPEC)
