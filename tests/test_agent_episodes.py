"""The SAC baseline's real episodes: one stable-baselines3 ``learn`` call per episode, from a seeded reset,
every transition (the last one included) in the replay buffer, nothing of the next episode played."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from velm.train.episodes import agent_episode


class _Env(gym.Env):
    """x' = x + 0.1 a; terminates after ``ends`` steps (None: never; truncated at ``horizon`` instead)."""

    observation_space = gym.spaces.Box(-10, 10, (1,), dtype=np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), dtype=np.float32)

    def __init__(self, horizon: int, ends: int | None):
        self.horizon, self.ends = horizon, ends

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.x = 0, np.array([self.np_random.uniform(-1, 1)], dtype=np.float32)
        return self.x.copy(), {}

    def step(self, a):
        self.t += 1
        self.x = (self.x + 0.1 * np.asarray(a, dtype=np.float32)).astype(np.float32)
        terminated = self.ends is not None and self.t >= self.ends
        return self.x.copy(), -float(self.x[0] ** 2), terminated, self.t >= self.horizon, \
            {"unsafe": bool(abs(self.x[0]) > 1), "action": np.asarray(a, dtype=float)}


def _agent(env):
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", env, buffer_size=200, learning_starts=4, batch_size=4, seed=0, device="cpu",
               policy_kwargs={"net_arch": [8]})


@pytest.mark.parametrize("ends", [None, 3])
def test_one_episode_per_call_with_every_transition_stored(ends):
    horizon = 6
    agent = _agent(_Env(horizon, ends))
    steps = ends or horizon
    first = agent_episode(agent, horizon, seed=11, episode_index=0)
    second = agent_episode(agent, horizon, seed=12, episode_index=1)
    for k, ep in enumerate((first, second)):
        assert ep.steps == steps and len(ep.transitions) == steps
        assert list(ep.transitions.t) == list(range(steps)) and set(ep.transitions.episode) == {k}
    assert agent.num_timesteps == 2 * steps and agent.replay_buffer.pos == 2 * steps   # the last ones too
    reset = _Env(horizon, ends).reset(seed=12)[0]
    assert np.allclose(second.transitions.states[0], reset)          # started from the seeded reset
    # the stored transitions are the recorded ones, in order
    assert np.allclose(agent.replay_buffer.observations[:steps, 0], first.transitions.states)
    assert np.allclose(agent.replay_buffer.next_observations[:steps, 0], first.transitions.next_states)
    buf = agent.replay_buffer          # SB3 marks a timeout done and masks it with ``timeouts``
    assert np.allclose(buf.dones[steps - 1] * (1 - buf.timeouts[steps - 1]), 1.0 if ends else 0.0)
