"""Real-environment episodes, recorded with their transitions and counters: episodes a method drives itself
(random, shielded) and episodes a stable-baselines3 agent drives while it learns (one ``learn`` call per episode,
from a reset with the episode's seed, so that an episode depends only on what a checkpoint holds)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np

from velm.benchmarks.rollout import Transitions
from velm.errors import ConfigError

__all__ = ["EpisodeResult", "run_episode", "random_episodes", "agent_episode"]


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


def agent_episode(agent, horizon: int, seed: int, episode_index: int) -> EpisodeResult:
    """One real episode that the stable-baselines3 ``agent`` plays while it learns (its ``learn`` for one
    episode's steps, training after each step as usual). The agent's single real environment is reset with
    ``seed`` first, so the episode depends only on the agent, its replay buffer, the random generators and the
    seed (what a checkpoint holds): a run resumed between two episodes plays the next one as the uninterrupted
    run does. An episode that ends before ``horizon`` (an environment that terminates) keeps its last
    transition and stops there."""
    venv = agent.get_env()
    if venv is None or venv.num_envs != 1:
        raise ConfigError("the SAC baseline learns in exactly one real environment")
    rec = _Recorder(agent.num_timesteps + horizon)
    venv.seed(seed)
    agent._last_obs = None            # stable-baselines3 starts a learn call with a reset when it has no last obs
    agent.learn(total_timesteps=horizon, reset_num_timesteps=False, callback=rec.callback(), progress_bar=False)
    if not rec.done:
        raise ConfigError(f"the real environment did not end its episode within the card's horizon {horizon}")
    tr = Transitions(np.array(rec.S), np.array(rec.A), np.array(rec.S2), np.full(len(rec.S), episode_index),
                     np.array(rec.T), np.array(rec.R, dtype=float), np.array(rec.U, dtype=bool))
    return EpisodeResult(rec.ret, rec.unsafe, len(rec.S), 0, 0, tr)


class _Recorder:
    """The steps of one episode, from stable-baselines3's step callbacks in a single real environment."""

    def __init__(self, target_timesteps: int):
        self.target, self.done = target_timesteps, False
        self.ret, self.unsafe = 0.0, 0
        self.S, self.A, self.S2, self.T, self.R, self.U = [], [], [], [], [], []

    def callback(self):
        from stable_baselines3.common.callbacks import BaseCallback

        rec = self

        class _Callback(BaseCallback):
            def _on_step(self) -> bool:
                loc = self.locals
                info = loc["infos"][0]
                s2 = info.get("terminal_observation", loc["new_obs"][0])
                # SB3 updates _last_obs after the callback: here it is still the state the action was taken in
                rec.step(self.model._last_obs[0], info["action"], s2, float(loc["rewards"][0]), bool(info["unsafe"]))
                if not loc["dones"][0]:
                    return True
                rec.done = True
                if self.model.num_timesteps < rec.target:
                    # ended before the horizon: store the last transition (SB3 stores it only after a callback
                    # that continues) and stop, so that the next learn call starts the next episode afresh
                    self.model._store_transition(loc["replay_buffer"], loc["buffer_actions"], loc["new_obs"],
                                                 loc["rewards"], loc["dones"], loc["infos"])
                    return False
                return True

        return _Callback()

    def step(self, s, a, s2, r: float, unsafe: bool) -> None:
        self.T.append(len(self.S))
        self.S.append(np.asarray(s, dtype=float))
        self.A.append(np.asarray(a, dtype=float))
        self.S2.append(np.asarray(s2, dtype=float))
        self.R.append(r)
        self.U.append(unsafe)
        self.ret += r
        self.unsafe += int(unsafe)
