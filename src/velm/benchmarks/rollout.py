"""Collecting transitions from an environment."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np

from velm.errors import ConfigError

__all__ = ["Transitions", "collect"]


@dataclass
class Transitions:
    """Real transitions (s_t, a_t, s_{t+1}) with their episode index, time step, reward and safety flag."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    episode: np.ndarray
    t: np.ndarray
    rewards: np.ndarray
    unsafe: np.ndarray

    def __len__(self) -> int:
        return len(self.states)

    def concat(self, other: "Transitions") -> "Transitions":
        return Transitions(*(np.concatenate([getattr(self, f), getattr(other, f)]) for f in self.__dataclass_fields__))

    @classmethod
    def empty(cls, n: int, m: int) -> "Transitions":
        z = np.zeros
        return cls(z((0, n)), z((0, m)), z((0, n)), z(0, int), z(0, int), z(0), z(0, bool))


def collect(env: gym.Env, episodes: int, seed: int = 0, policy: str | Callable = "random") -> Transitions:
    """Run ``episodes`` full episodes and return every transition.

    ``policy`` is ``"random"`` (uniform in the action box, from a generator seeded with ``seed``), ``"zero"``, or a
    callable ``(state, t) -> action``. Episode i is reset with seed ``seed + i``.
    """
    if episodes < 1:
        raise ConfigError(f"episodes must be positive, got {episodes}")
    space = env.action_space
    rng = np.random.default_rng(seed)
    if policy == "random":
        act = lambda s, t: rng.uniform(space.low, space.high)  # noqa: E731
    elif policy == "zero":
        act = lambda s, t: np.zeros(space.shape)  # noqa: E731
    elif callable(policy):
        act = policy
    else:
        raise ConfigError(f"unknown policy {policy!r}: use 'random', 'zero' or a callable")
    rows: dict[str, list] = {k: [] for k in ("s", "a", "s2", "ep", "t", "r", "u")}
    for ep in range(episodes):
        s, _ = env.reset(seed=seed + ep)
        t = 0
        while True:
            a = np.asarray(act(s, t), dtype=float)
            s2, r, terminated, truncated, info = env.step(a)
            rows["s"].append(s)
            rows["a"].append(info.get("action", a))
            rows["s2"].append(s2)
            rows["ep"].append(ep)
            rows["t"].append(t)
            rows["r"].append(r)
            rows["u"].append(bool(info.get("unsafe", False)))
            s, t = s2, t + 1
            if terminated or truncated:
                break
    return Transitions(
        np.array(rows["s"]), np.array(rows["a"]), np.array(rows["s2"]), np.array(rows["ep"]),
        np.array(rows["t"]), np.array(rows["r"], dtype=float), np.array(rows["u"], dtype=bool),
    )
