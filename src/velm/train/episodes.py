"""Real-environment episodes, recorded with their transitions and counters: episodes a method drives itself
(random, shielded) and episodes a stable-baselines3 agent drives while it learns."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np

from velm.benchmarks.rollout import Transitions

__all__ = ["EpisodeResult", "run_episode", "random_episodes", "AgentEpisodeRecorder"]


@dataclass
class EpisodeResult:
    """One real episode: its return, unsafe steps, shield interventions and transitions."""

    ret: float
    unsafe_steps: int
    steps: int
    interventions: int
    model_outside: int
    transitions: Transitions


def run_episode(env: gym.Env, act: Callable[[np.ndarray, int], np.ndarray], seed: int, episode_index: int,
                on_step: Callable[[np.ndarray, np.ndarray, np.ndarray, int, dict], None] | None = None
                ) -> EpisodeResult:
    """Run one full episode with ``act(state, t) -> action``; ``on_step(s, a, s_next, t, info)`` after each step.

    Shield interventions and model-outside events are counted from ``info["intervened"]`` and
    ``info["model_outside"]`` (what :class:`velm.shield.wrapper.ShieldedEnv` reports; 0 without a shield).
    """
    s, _ = env.reset(seed=seed)
    S, A, S2, T, R, U = [], [], [], [], [], []
    ret, unsafe, interventions, outside, t = 0.0, 0, 0, 0, 0
    while True:
        a = act(s, t)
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
        interventions += int(info.get("intervened", False))
        outside += int(info.get("model_outside", False))
        if on_step is not None:
            on_step(s, a_used, s2, t, info)
        s, t = s2, t + 1
        if terminated or truncated:
            break
    tr = Transitions(np.array(S), np.array(A), np.array(S2), np.full(len(S), episode_index), np.array(T),
                     np.array(R, dtype=float), np.array(U, dtype=bool))
    return EpisodeResult(ret, unsafe, t, interventions, outside, tr)


def random_episodes(ctx, episodes: int, phase: str = "random", after_each: Callable[[], None] | None = None
                    ) -> None:
    """Real episodes with uniform random actions (epoch 0 of a model-based method), recorded and counted,
    until ``episodes`` real episodes exist; ``after_each()`` runs after each one (e.g. a checkpoint, so that a
    kill loses no finished episode)."""
    space = ctx.env.action_space
    rng = ctx.rng
    while ctx.state.episodes_done < episodes:
        k = ctx.state.episodes_done
        ep = run_episode(ctx.env, lambda s, t: rng.uniform(space.low, space.high), ctx.next_episode_seed(), k)
        ctx.record_episode(ep, phase)
        if after_each is not None:
            after_each()


class AgentEpisodeRecorder:
    """Turns stable-baselines3's step callbacks in the real env (one env) into recorded real episodes; the
    callback stops the agent's ``learn`` once ``episodes`` episodes are recorded."""

    def __init__(self, ctx, episodes: int, phase: str):
        self.ctx, self.episodes, self.phase = ctx, episodes, phase
        self.written = 0
        self._clear()

    def _clear(self) -> None:
        self.ret, self.unsafe, self.steps = 0.0, 0, 0
        self.S, self.A, self.S2, self.T, self.R, self.U = [], [], [], [], [], []

    def callback(self):
        from stable_baselines3.common.callbacks import BaseCallback

        rec = self

        class _Callback(BaseCallback):
            def _on_step(self) -> bool:
                info = self.locals["infos"][0]
                new_obs = self.locals["new_obs"][0]
                s2 = info.get("terminal_observation", new_obs)
                # SB3 updates _last_obs after the callback: here it is still the state the action was taken in
                rec.step(self.model._last_obs[0], info["action"], s2, float(self.locals["rewards"][0]),
                         bool(info["unsafe"]))
                if self.locals["dones"][0]:
                    rec.flush()
                return rec.written < rec.episodes

        return _Callback()

    def step(self, s, a, s2, r: float, unsafe: bool) -> None:
        self.S.append(np.asarray(s, dtype=float))
        self.A.append(np.asarray(a, dtype=float))
        self.S2.append(np.asarray(s2, dtype=float))
        self.T.append(self.steps)
        self.R.append(r)
        self.U.append(unsafe)
        self.ret += r
        self.unsafe += int(unsafe)
        self.steps += 1

    def flush(self) -> None:
        k = self.ctx.state.episodes_done
        tr = Transitions(np.array(self.S), np.array(self.A), np.array(self.S2), np.full(len(self.S), k),
                         np.array(self.T), np.array(self.R), np.array(self.U, dtype=bool))
        self.ctx.record_episode(EpisodeResult(self.ret, self.unsafe, self.steps, 0, 0, tr), self.phase)
        self.written += 1
        self._clear()
