"""Real-environment episodes: random (epoch 0) and shielded, with their transitions and counters."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np

from velm.benchmarks.rollout import Transitions

__all__ = ["EpisodeResult", "run_episode"]


@dataclass
class EpisodeResult:
    """One real episode: its return, unsafe steps, shield interventions and transitions."""

    ret: float
    unsafe_steps: int
    steps: int
    interventions: int
    model_outside: int
    transitions: Transitions


def run_episode(env: gym.Env, act: Callable[[np.ndarray, int], tuple[np.ndarray, bool]], seed: int,
                episode_index: int, on_step: Callable[[np.ndarray, np.ndarray, np.ndarray, int, bool], None] | None = None
                ) -> EpisodeResult:
    """Run one full episode; ``act(state, t) -> (action, intervened)``; ``on_step(s, a, s_next, t, intervened)``."""
    s, _ = env.reset(seed=seed)
    S, A, S2, T, R, U = [], [], [], [], [], []
    ret, unsafe, interventions, t = 0.0, 0, 0, 0
    while True:
        a, intervened = act(s, t)
        s2, r, terminated, truncated, info = env.step(a)
        a_used = info.get("action", np.asarray(a, dtype=float))
        S.append(s)
        A.append(a_used)
        S2.append(s2)
        T.append(t)
        R.append(r)
        U.append(bool(info["unsafe"]))
        ret += float(r)
        unsafe += int(info["unsafe"])
        interventions += int(intervened)
        if on_step is not None:
            on_step(s, a_used, s2, t, intervened)
        s, t = s2, t + 1
        if terminated or truncated:
            break
    tr = Transitions(np.array(S), np.array(A), np.array(S2), np.full(len(S), episode_index), np.array(T),
                     np.array(R, dtype=float), np.array(U, dtype=bool))
    return EpisodeResult(ret, unsafe, t, interventions, 0, tr)
