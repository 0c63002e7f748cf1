"""Adapters for users of other safe-RL APIs."""

from __future__ import annotations

import gymnasium as gym

__all__ = ["SafetyGymnasiumAdapter"]


class SafetyGymnasiumAdapter(gym.Wrapper):
    """safety-gymnasium's convention: ``step`` returns ``(obs, reward, cost, terminated, truncated, info)``."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["cost"]), terminated, truncated, info
