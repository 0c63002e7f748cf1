"""The shield as a Gymnasium wrapper: ``step(action)`` treats ``action`` as a proposal and plays what the
shield lets through (the proposal, or the verified controller's action), reporting the decision in ``info``.

``info`` gains, at every step: ``proposed_action`` (the proposal as given), ``shield_action`` (the action sent
to the wrapped environment), ``intervened`` (the shield replaced the proposal), ``model_outside`` (the state was
in no verified box: the real system left the model's F) and ``unproven_fallback`` (the played fallback's sound
image missed the verified boxes, see :mod:`velm.shield.shield`) and ``past_horizon`` (t >= H: the verified
horizon is over and nothing is guaranteed). The wrapped environment's own ``info`` keys
(``action``, ``cost``, ``unsafe``) are kept.

The observation must be the state the shield was verified on (true of every velm environment). The step
index the shield needs is counted from ``reset``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from velm.errors import ConfigError
from velm.shield.shield import Shield

__all__ = ["ShieldedEnv"]


class ShieldedEnv(gym.Wrapper):
    """``ShieldedEnv(env, shield)``: every action passed to ``step`` goes through ``shield.filter``."""

    def __init__(self, env: gym.Env, shield: Shield):
        if not isinstance(shield, Shield):
            raise ConfigError(f"ShieldedEnv needs a velm.shield.Shield, got {type(shield).__name__}")
        super().__init__(env)
        self.shield = shield
        self._state: np.ndarray | None = None
        self._t = 0

    @property
    def t(self) -> int:
        """The index of the next step within the episode."""
        return self._t

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._state, self._t = np.asarray(obs, dtype=float), 0
        return obs, info

    def proposal(self) -> np.ndarray:
        """The shield's own policy's action at the current state (what ``step`` plays when that policy proposes)."""
        if self.shield.policy is None:
            raise ConfigError("this shield was built without a policy: pass proposed actions to step()")
        self._require_reset()
        return self.shield.policy(self._state[None])[0]

    def step(self, action: Any):
        self._require_reset()
        stats = self.shield.stats
        outside, unproven, past = stats.model_outside, stats.unproven_fallbacks, stats.past_horizon
        proposed = np.asarray(action, dtype=float)
        played, intervened = self.shield.filter(self._state, self._t, proposed)
        obs, reward, terminated, truncated, info = self.env.step(played)
        info = {**info, "proposed_action": proposed, "shield_action": played, "intervened": bool(intervened),
                "model_outside": stats.model_outside > outside,
                "unproven_fallback": stats.unproven_fallbacks > unproven,
                "past_horizon": stats.past_horizon > past}
        self._state, self._t = np.asarray(obs, dtype=float), self._t + 1
        return obs, reward, terminated, truncated, info

    def _require_reset(self) -> None:
        if self._state is None:
            raise ConfigError("call reset() before step(): the shield needs the current state")
