"""Problem cards (no dynamics) and a user's Gymnasium environment seen through one (ProblemEnv)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from velm.benchmarks import card_from_dict, collect, load_card, make
from velm.benchmarks.gym_env import ProblemEnv
from velm.errors import CardError, ConfigError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _examples_module():
    spec = importlib.util.spec_from_file_location("gym_envs_example", EXAMPLES / "gym_envs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _problem(**changes):
    d = {"name": "toy", "state": ["x"], "action": {"names": ["u"], "low": [-1.0], "high": [1.0]},
         "horizon": 5, "initial": {"x": [-0.1, 0.1]}, "safe": "abs(x) <= 1", "reward": "env"}
    d.update(changes)
    return card_from_dict(d, source="toy.yaml")


class _Walk(gym.Env):
    """x' = x + u (float32), started at ``start``; reward -x^2; terminates never."""

    def __init__(self, start=0.0):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, shape=(1,), dtype=np.float32)
        self.start = start

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([self.start], dtype=np.float32)
        return self.x.copy(), {}

    def step(self, a):
        self.x = (self.x + np.asarray(a, dtype=np.float32)).astype(np.float32)
        return self.x.copy(), float(-self.x[0] ** 2), False, False, {}


def test_problem_card_has_no_dynamics_and_says_how_to_train_it():
    c = _problem()
    assert not c.has_dynamics and c.env_reward and c.dt is None
    with pytest.raises(CardError, match="problem card without dynamics"):
        make(c)
    with pytest.raises(CardError, match="problem card without dynamics"):
        c.true_model()
    assert "dynamics" not in c.to_dict() and card_from_dict(c.to_dict()).to_dict() == c.to_dict()


@pytest.mark.parametrize("changes,fragment", [
    ({"reward": "env", "dt": 0.1, "dynamics": {"x": "x + dt*u"}}, "for problem cards without dynamics"),
    ({"dynamics": {"x": "x + u"}}, "field 'dt': is required"),
    ({"noise": {"w": {"kind": "normal", "scale": 0.1}}}, "cannot have them"),
    ({"reward": "x + dt"}, "unknown name 'dt'"),
])
def test_problem_card_errors(changes, fragment):
    with pytest.raises(CardError, match=fragment):
        _problem(**changes)


def test_problem_env_adds_cost_clips_actions_truncates_at_the_horizon():
    env = ProblemEnv(_Walk(), _problem())
    s, info = env.reset(seed=0)
    assert s.dtype == np.float64 and info["t"] == 0
    rewards, costs = [], []
    for t in range(5):
        s, r, term, trunc, info = env.step([5.0])  # clipped to the card's action box [-1, 1]
        rewards.append(r)
        costs.append(info["cost"])
        assert info["action"].tolist() == [1.0] and info["action_clipped"]
        assert trunc == (t == 4) and not term
    assert s.tolist() == [5.0]
    assert costs == [0.0, 1.0, 1.0, 1.0, 1.0]  # x = 1 is safe, 2..5 are not
    assert rewards == [-1.0, -4.0, -9.0, -16.0, -25.0]  # the environment's own reward (reward: env)


def test_problem_env_uses_the_card_reward_expression():
    env = ProblemEnv(_Walk(), _problem(reward="10*x - cost"))
    env.reset(seed=0)
    _, r1, *_ = env.step([1.0])
    _, r2, _, _, info = env.step([1.0])
    assert (r1, r2) == (10.0, 19.0) and info["env_reward"] == -4.0


def test_problem_env_refuses_broken_promises():
    with pytest.raises(ConfigError, match="outside the problem card's initial box: x = 0.5"):
        ProblemEnv(_Walk(start=0.5), _problem()).reset(seed=0)
    with pytest.raises(ConfigError, match="is not inside the environment's"):
        ProblemEnv(_Walk(), _problem(action={"names": ["u"], "low": [-3.0], "high": [3.0]}))
    with pytest.raises(ConfigError, match="Box of shape"):
        ProblemEnv(gym.make("CartPole-v1"), _problem())


@pytest.mark.parametrize("stem,factory", [("gym_pendulum", "pendulum"), ("gym_pendulum_angle", "pendulum_angle"),
                                          ("gym_mountaincar", "mountain_car")])
def test_example_problems_run_gymnasiums_own_envs(stem, factory):
    c = load_card(EXAMPLES / f"{stem}.yaml")
    env = ProblemEnv(getattr(_examples_module(), factory)(), c)
    tr = collect(env, 2, seed=0)
    assert len(tr) == 2 * c.horizon or stem == "gym_mountaincar"  # the car may terminate at the goal
    assert np.all(tr.states >= c.state_clip_low) and np.all(tr.states <= c.state_clip_high)
    assert np.array_equal(tr.unsafe, ~c.spec_obj().holds(tr.next_states))


def test_problem_env_reports_the_observation_dtype():
    assert ProblemEnv(_Walk(), _problem()).observation_dtype == np.float32
