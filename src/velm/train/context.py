"""What every training method shares while it runs: config, card, real environment, run directory, the
counters, the real transitions gathered so far, the seeded RNGs, the SAC agent and the progress callback; and
the two ways results leave a run (one metrics row per real episode, one epochs row per epoch)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from velm.benchmarks import Transitions, make
from velm.train.config import TrainConfig
from velm.train.episodes import EpisodeResult
from velm.train.records import RunState
from velm.train.rundir import RunDir

__all__ = ["RunContext", "ProgressFn", "episode_seed"]

ProgressFn = Callable[[dict], None]


def episode_seed(cfg: TrainConfig, k: int) -> int:
    """The seed real episode ``k`` of a run resets its environment with."""
    return cfg.seed * 100_003 + k


def _seed_everything(seed: int, threads: int) -> np.random.Generator:
    import random

    import torch
    from threadpoolctl import threadpool_limits

    random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    threadpool_limits(limits=threads)  # BLAS too: small matrices, shared cores
    return np.random.default_rng(seed)


class RunContext:
    """The shared parts of one run; a method's loop reads and advances them.

    ``env``: the real environment (a user's environment through its problem card,
    :class:`velm.benchmarks.gym_env.ProblemEnv`); None: the card's own dynamics (``make(card)``)."""

    def __init__(self, cfg: TrainConfig, card: Any, rd: RunDir, progress: ProgressFn | None = None,
                 env: Any = None):
        self.cfg, self.card, self.rd = cfg, card, rd
        self.progress: ProgressFn = progress or (lambda e: None)
        self.env = make(card) if env is None else env
        self.model_reward: Any = None   # the learned reward of the model episodes (cards with ``reward: env``)
        self.state = RunState()
        self.data = Transitions.empty(card.n_state, card.n_action)
        self.rng = _seed_everything(cfg.seed, cfg.torch_threads)
        self.agent: Any = None          # the stable-baselines3 agent, once a method created one
        self.tb = None                  # the TensorBoard/SB3-format logger (cfg.tensorboard), see velm.train.tblog
        if cfg.tensorboard:
            from velm.train.tblog import RunLogger

            self.tb = RunLogger(Path(cfg.tensorboard) / rd.path.name, ["tensorboard", "csv"])

    @property
    def budget_left(self) -> int:
        """Real episodes the run may still play."""
        return self.cfg.real_episodes - self.state.episodes_done

    def next_episode_seed(self) -> int:
        return episode_seed(self.cfg, self.state.episodes_done)

    def record_episode(self, ep: EpisodeResult, phase: str) -> None:
        """One real episode: a metrics.csv row, the counters, and its transitions added to the data."""
        st = self.state
        st.cumulative_unsafe += ep.unsafe_steps
        row = {"episode": st.episodes_done, "epoch": st.epoch, "phase": phase, "return": ep.ret,
               "unsafe_steps": ep.unsafe_steps, "cumulative_unsafe_steps": st.cumulative_unsafe, "steps": ep.steps,
               "interventions": ep.interventions,
               "intervention_rate": ep.interventions / ep.steps if ep.steps else 0.0,
               "model_outside": ep.model_outside, "seed": episode_seed(self.cfg, st.episodes_done)}
        self.rd.append_metrics(row)
        st.episodes_done += 1
        if self.tb is not None:
            self.tb.episode(row, st.episodes_done)
        self.data = self.data.concat(ep.transitions)
        self.progress({"kind": "episode", **row, "budget": self.cfg.real_episodes})

    def record_epoch(self, row: dict) -> None:
        """One epochs.csv row for the current epoch (the counters are added here)."""
        full = {"epoch": self.state.epoch, "real_episodes": self.state.episodes_done,
                "cumulative_unsafe_steps": self.state.cumulative_unsafe, **row}
        self.rd.append_epoch(full)
        if self.tb is not None:
            self.tb.epoch(full, self.state.episodes_done)
        self.state.epochs_done += 1

    def close(self) -> None:
        """Flush and close what the run keeps open (the TensorBoard logger)."""
        if self.tb is not None:
            self.tb.close()
            self.tb = None
