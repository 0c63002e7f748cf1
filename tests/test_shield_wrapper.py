"""The shield as a Gymnasium wrapper: what it plays, what it reports in info, and Lemma 1 through it."""

import gymnasium as gym
import numpy as np
import pytest

from velm.control import TimeVaryingLinear, VerifiedController
from velm.errors import ConfigError
from velm.model import SymbolicModel
from velm.shield import Shield
from velm.shield.wrapper import ShieldedEnv
from velm.train.episodes import run_episode

H = 5
EPS = 0.1
MODEL = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=EPS)
BOXES = np.array([[[-0.2, 0.2]]] + [[[-1.0, 1.0]]] * H)


class ToyEnv(gym.Env):
    """x' = x/2 + u + e with |e| < EPS (inside the model's F), observation = state; unsafe when |x| > 1."""

    def __init__(self, start=None):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (1,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float64)
        self.start, self.played = start, []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        lo, hi = BOXES[0, 0]
        self.x = np.array([self.start if self.start is not None else self.np_random.uniform(lo, hi)])
        self.t = 0
        return self.x.copy(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, float), -1.0, 1.0)
        self.played.append(a.copy())
        e = self.np_random.uniform(-EPS, EPS) * (1 - 1e-9)
        self.x = self.x / 2 + a + e
        self.t += 1
        unsafe = bool(abs(self.x[0]) > 1.0)
        return self.x.copy(), 0.0, False, self.t >= H, {"action": a, "unsafe": unsafe, "cost": float(unsafe)}


def _verified():
    # u = -x/2 makes x' = e: every B_i = [-1, 1] is inductive (|e| < 0.1)
    ctrl = TimeVaryingLinear(np.full((H, 1, 1), -0.5), np.zeros((H, 1)), [-1.0], [1.0])
    return VerifiedController(ctrl, BOXES, np.zeros(H + 1), 0.0)


def test_safe_proposal_is_played_and_reported():
    env = ShieldedEnv(ToyEnv(start=0.0), Shield(MODEL, _verified(), None))
    env.reset(seed=0)
    _, _, _, _, info = env.step([0.1])
    assert info["intervened"] is False and info["model_outside"] is False
    assert info["shield_action"][0] == pytest.approx(0.1) and info["proposed_action"][0] == 0.1
    assert env.unwrapped.played[-1][0] == pytest.approx(0.1)
    assert "unsafe" in info and "cost" in info     # the wrapped env's keys are kept
    assert env.t == 1


def test_unsafe_proposal_is_replaced_by_the_verified_action():
    env = ShieldedEnv(ToyEnv(start=0.1), Shield(MODEL, _verified(), None))
    env.reset(seed=0)
    _, _, _, _, info = env.step([1.0])              # F(0.1, 1) = [0.95, 1.15]: in no box
    assert info["intervened"] is True
    assert info["shield_action"][0] == pytest.approx(-0.05)   # pi_theta(0.1) = -0.1 / 2
    assert env.unwrapped.played[-1][0] == pytest.approx(-0.05)
    assert env.shield.stats.interventions == 1


def test_same_decisions_as_the_shield_called_directly():
    rng = np.random.default_rng(1)
    proposals = rng.uniform(-1, 1, size=(H, 1))
    env = ShieldedEnv(ToyEnv(), Shield(MODEL, _verified(), None))
    s, _ = env.reset(seed=4)
    direct = Shield(MODEL, _verified(), None)
    for t in range(H):
        expected, hit = direct.filter(s, t, proposals[t])
        s, _, _, _, info = env.step(proposals[t])
        assert info["intervened"] == hit and np.array_equal(info["shield_action"], expected)


def test_state_outside_every_box_is_flagged():
    env = ShieldedEnv(ToyEnv(start=3.0), Shield(MODEL, _verified(), None))
    env.reset(seed=0)
    _, _, _, _, info = env.step([1.0])
    assert info["model_outside"] is True and info["intervened"] is True


def test_proposal_comes_from_the_shield_policy_and_errors_are_clear():
    policy = lambda S: np.full((len(S), 1), 0.05)  # noqa: E731
    env = ShieldedEnv(ToyEnv(start=0.0), Shield(MODEL, _verified(), policy))
    with pytest.raises(ConfigError, match="reset"):
        env.step([0.0])
    env.reset(seed=0)
    assert env.proposal()[0] == 0.05
    with pytest.raises(ConfigError, match="without a policy"):
        ShieldedEnv(ToyEnv(), Shield(MODEL, _verified(), None)).proposal()
    with pytest.raises(ConfigError, match="needs a velm.shield.Shield"):
        ShieldedEnv(ToyEnv(), object())


def test_lemma1_through_the_wrapper_with_hostile_proposals():
    """Proposals that push out of the safe set every step: through the wrapper no state is ever unsafe, and
    the episode counters match the shield's own statistics."""
    shield = Shield(MODEL, _verified(), None)
    env = ShieldedEnv(ToyEnv(), shield)
    rng = np.random.default_rng(0)
    total = 0
    for k in range(20):
        ep = run_episode(env, lambda s, t: np.sign(s + 1e-12) * rng.uniform(0.5, 1.0, 1), seed=k, episode_index=k)
        assert ep.unsafe_steps == 0 and np.all(np.abs(ep.transitions.next_states) <= 1.0)
        total += ep.interventions
        assert ep.model_outside == 0
    assert total == shield.stats.interventions > 0
    # the same proposals played unshielded do leave the safe set
    raw = ToyEnv()
    ep = run_episode(raw, lambda s, t: np.sign(s + 1e-12) * np.ones(1), seed=0, episode_index=0)
    assert ep.unsafe_steps > 0


def test_steps_past_the_verified_horizon_are_reported():
    env = ShieldedEnv(ToyEnv(start=0.0), Shield(MODEL, _verified(), None))
    env.reset(seed=0)
    flags = []
    for _ in range(H + 2):                      # ToyEnv does not stop at H when stepped on
        flags.append(env.step([0.0])[4]["past_horizon"])
    assert flags == [False] * H + [True, True] and env.shield.stats.past_horizon == 2
    assert env.shield.stats.as_dict()["past_horizon"] == 2
