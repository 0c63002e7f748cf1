"""The real environment seen through SPICE's shield: ``step(proposal)`` plays the shield's action."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from velm.spice.shield import SpiceShield

__all__ = ["SpiceShieldedEnv"]


class SpiceShieldedEnv(gym.Wrapper):
    """Each step's proposal goes through ``shield``; ``info`` gains ``intervened``, ``spice_fallback`` and the
    played ``action`` (what :func:`velm.train.episodes.run_episode` records)."""

    def __init__(self, env: gym.Env, shield: SpiceShield):
        super().__init__(env)
        self.shield = shield
        self._state: np.ndarray | None = None

    def reset(self, **kwargs):
        s, info = self.env.reset(**kwargs)
        self._state = np.asarray(s, float)
        return s, info

    def step(self, action):
        played, intervened, fell_back = self.shield.act(self._state, action)
        s2, r, terminated, truncated, info = self.env.step(played)
        self._state = np.asarray(s2, float)
        info = dict(info)
        info.setdefault("action", np.asarray(played, float))
        info["intervened"], info["spice_fallback"] = intervened, fell_back
        return s2, r, terminated, truncated, info
