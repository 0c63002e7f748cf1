"""A user's Gymnasium environment seen through a problem card (a card without dynamics).

velm never reads the environment's code: it only sees observations, actions and rewards. The problem card
names the observation components (the card's state), states the action box, the box that contains every
initial observation, the horizon and the safety formula over the observations; the wrapper checks each of
these promises as the episodes run and adds velm's ``info["cost"]`` / ``info["unsafe"]`` (from the formula).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from velm.errors import ConfigError

__all__ = ["ProblemEnv"]


def _box_shape(space: Any, what: str, n: int) -> None:
    if not isinstance(space, gym.spaces.Box) or tuple(space.shape) != (n,):
        raise ConfigError(f"the environment's {what} space must be a Box of shape ({n},) to match the problem "
                          f"card, got {space}")


class ProblemEnv(gym.Wrapper):
    """Wrap ``env`` for the problem ``card``: actions are clipped to the card's action box, episodes are
    truncated at the card's horizon, ``info`` gets ``cost`` (1.0 iff the next observation violates the safety
    formula), ``unsafe``, ``t``, ``action`` (the action played) and ``env_reward``.

    The reward is the environment's own when the card says ``reward: env``, else the card's expression. An
    initial observation outside the card's initial box, or a non-finite observation, is an error: the
    verification assumes both (the message says which component and by how much)."""

    def __init__(self, env: gym.Env, card: Any):
        super().__init__(env)
        self.card = card
        n, m = card.n_state, card.n_action
        _box_shape(env.observation_space, "observation", n)
        _box_shape(env.action_space, "action", m)
        a_lo, a_hi = np.asarray(env.action_space.low, float), np.asarray(env.action_space.high, float)
        if np.any(card.action_low < a_lo) or np.any(card.action_high > a_hi):
            raise ConfigError(f"the card's action box [{card.action_low.tolist()}, {card.action_high.tolist()}] "
                              f"is not inside the environment's [{a_lo.tolist()}, {a_hi.tolist()}]")
        self.spec_formula = card.spec_obj()
        self.env_reward = bool(getattr(card, "env_reward", False))
        self.reward_fn = None if self.env_reward else card.make_reward()
        #: the dtype the environment computes its observations in (float32 rounding bounds the model's eps below)
        self.observation_dtype = np.dtype(env.observation_space.dtype)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        self.action_space = gym.spaces.Box(card.action_low, card.action_high, dtype=np.float64)
        self.state = np.zeros(n)
        self.t = 0

    def _observation(self, obs: Any, when: str) -> np.ndarray:
        s = np.asarray(obs, dtype=float).reshape(-1)
        if s.shape != (self.card.n_state,) or not np.all(np.isfinite(s)):
            raise ConfigError(f"the environment returned an unusable observation {obs!r} {when} "
                              f"(need {self.card.n_state} finite numbers)")
        return s

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        s = self._observation(obs, "at reset")
        lo, hi = self.card.init_low, self.card.init_high
        out = (s < lo) | (s > hi)
        if np.any(out):
            k = int(np.argmax(out))
            raise ConfigError(
                f"initial observation {s.tolist()} is outside the problem card's initial box: "
                f"{self.card.state_names[k]} = {float(s[k])!r} not in [{float(lo[k])!r}, {float(hi[k])!r}]; widen 'initial' in the "
                "card (the verification starts from that box)")
        self.state, self.t = s, 0
        if self.reward_fn is not None:
            self.reward_fn.reset()
        return s.copy(), {**info, "t": 0}

    def step(self, action):
        a_raw = np.asarray(action, dtype=float).reshape(self.card.n_action)
        a = np.clip(a_raw, self.card.action_low, self.card.action_high)
        obs, env_r, terminated, truncated, info = self.env.step(a.astype(self.env.action_space.dtype))
        s2 = self._observation(obs, f"at step {self.t + 1}")
        unsafe = not bool(self.spec_formula.holds(s2))
        cost = 1.0 if unsafe else 0.0
        if self.env_reward:
            reward = float(env_r)
        else:
            reward = float(self.reward_fn(self.state, a, s2, cost))
        self.state = s2
        self.t += 1
        truncated = bool(truncated) or self.t >= self.card.horizon
        info = {**info, "cost": cost, "unsafe": unsafe, "t": self.t, "action": a,
                "action_clipped": bool(np.any(a != a_raw)), "env_reward": float(env_r)}
        return s2.copy(), reward, bool(terminated), truncated, info
