"""The benchmark environments: any card becomes a Gymnasium environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from velm.benchmarks.card import Card
from velm.benchmarks.compiled import Dynamics

__all__ = ["VelmEnv"]


class VelmEnv(gym.Env):
    """A discrete-time benchmark built from a :class:`Card`.

    ``step`` clips the action to the action box, draws the card's noise from the seeded generator, applies the
    update, clips the state if the card says so, and reports ``info["cost"]`` (1.0 iff the successor violates the
    safety formula) and ``info["unsafe"]``. There is no termination; episodes are truncated at the horizon.
    """

    metadata = {"render_modes": []}

    def __init__(self, card: Card):
        super().__init__()
        self.card = card
        self.spec_formula = card.spec_obj()
        self.dynamics = Dynamics(card)
        self.reward_fn = card.make_reward()
        n = card.n_state
        if card.state_clip_low is not None:
            obs_low, obs_high = card.state_clip_low, card.state_clip_high
        else:
            obs_low, obs_high = np.full(n, -np.inf), np.full(n, np.inf)
        self.observation_space = gym.spaces.Box(obs_low, obs_high, dtype=np.float64)
        self.action_space = gym.spaces.Box(card.action_low, card.action_high, dtype=np.float64)
        self.state = np.zeros(n)
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            state = np.array(options["state"], dtype=float)
            if state.shape != (self.card.n_state,):
                raise ValueError(f"options['state'] must have shape ({self.card.n_state},), got {state.shape}")
        else:
            state = self.np_random.uniform(self.card.init_low, self.card.init_high)
        self.state = state
        self.t = 0
        self.reward_fn.reset()
        return self.state.copy(), {"t": 0}

    def step(self, action):
        a_raw = np.asarray(action, dtype=float).reshape(self.card.n_action)
        a = np.clip(a_raw, self.card.action_low, self.card.action_high)
        w = self.dynamics.sample_noise(self.np_random)
        s_next = self.dynamics(self.state, a, w)
        if self.card.state_clip_low is not None:
            s_next = np.clip(s_next, self.card.state_clip_low, self.card.state_clip_high)
        unsafe = not bool(self.spec_formula.holds(s_next))
        cost = 1.0 if unsafe else 0.0
        reward = float(self.reward_fn(self.state, a, s_next, cost))
        self.state = s_next
        self.t += 1
        truncated = self.t >= self.card.horizon
        info = {"cost": cost, "unsafe": unsafe, "t": self.t, "action": a, "action_clipped": bool(np.any(a != a_raw))}
        return s_next.copy(), reward, False, truncated, info
