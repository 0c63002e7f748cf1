"""A loaded policy's shield as a Gymnasium wrapper, for users who step the environment themselves.

``env = ShieldedActionWrapper(env, policy)``: ``step(action)`` treats ``action`` as a proposal (from the run's
own agent, ``policy.propose(obs)``, or from any other controller) and sends the environment what the policy's
shield lets through: the proposal (clipped to the action box) or the verified controller's action. The step
index the shield needs is counted from ``reset``.

``info`` gains at every step: ``proposed_action``, ``shield_action`` (the action sent to the environment),
``intervened``, ``model_outside`` (the state was in no verified box: the real system left the model's F),
``unproven_fallback`` and ``past_horizon`` (see :mod:`velm.shield.wrapper`, whose keys these are); all False
for an unshielded policy. The environment's own ``info`` keys are kept.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from velm.deploy.policy import DeployedPolicy
from velm.errors import ConfigError

__all__ = ["ShieldedActionWrapper"]

#: the info keys that report a shield event of the step (from the change of the shield's counters)
_EVENTS = ("model_outside", "unproven_fallback", "past_horizon")


class ShieldedActionWrapper(gym.Wrapper):
    """``ShieldedActionWrapper(env, policy)``: every action passed to ``step`` goes through ``policy.filter``."""

    def __init__(self, env: gym.Env, policy: DeployedPolicy):
        if not isinstance(policy, DeployedPolicy):
            raise ConfigError(f"ShieldedActionWrapper needs a policy from velm.load, got {type(policy).__name__}")
        super().__init__(env)
        self.policy = policy
        self._obs: np.ndarray | None = None
        self._t = 0

    @property
    def t(self) -> int:
        """The index of the next step within the episode."""
        return self._t

    @property
    def obs(self) -> np.ndarray:
        """The current observation (the state the next step's shield decision is about)."""
        self._require_reset()
        return self._obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs, self._t = np.asarray(obs, dtype=float), 0
        self.policy.reset()
        return obs, info

    def step(self, action: Any):
        self._require_reset()
        stats = self.policy.stats
        before = _counters(stats)
        proposed = np.asarray(action, dtype=float)
        played, intervened = self.policy.filter(self._obs, self._t, proposed)
        obs, reward, terminated, truncated, info = self.env.step(played)
        after = _counters(stats)
        info = {**info, "proposed_action": proposed, "shield_action": played, "intervened": intervened,
                **{k: a > b for k, a, b in zip(_EVENTS, after, before)}}
        self._obs, self._t = np.asarray(obs, dtype=float), self._t + 1
        return obs, reward, terminated, truncated, info

    def _require_reset(self) -> None:
        if self._obs is None:
            raise ConfigError("call reset() before step(): the shield needs the current observation")


def _counters(stats: Any) -> tuple[int, int, int]:
    """The shield's event counters in the order of ``_EVENTS`` (zeros without a shield)."""
    if stats is None:
        return 0, 0, 0
    return stats.model_outside, stats.unproven_fallbacks, stats.past_horizon
