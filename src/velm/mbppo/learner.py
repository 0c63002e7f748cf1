"""Everything MBPPO-Lagrangian learns, in one object: the dynamics ensemble, the actor-critic with its
optimiser, and the Lagrange multiplier; one epoch's two steps (:meth:`fit_model`, :meth:`train_policy`), and
the bytes a checkpoint keeps of all of it (weights, optimiser moments, multiplier)."""

from __future__ import annotations

import io
from typing import Callable

import numpy as np
import torch

from velm.mbppo.config import MBPPOConfig
from velm.mbppo.ensemble import DynamicsEnsemble, FitReport
from velm.mbppo.lagrange import LagrangeMultiplier
from velm.mbppo.ppo import ActorCritic, ppo_update
from velm.mbppo.rollout import ModelTask, RolloutStats, model_rollouts

__all__ = ["MBPPOLearner"]


class MBPPOLearner:
    """The ensemble, the policy with its reward and cost critics, and lambda, for one card."""

    def __init__(self, n_state: int, action_low: np.ndarray, action_high: np.ndarray, cfg: MBPPOConfig):
        self.cfg = cfg
        self.ensemble = DynamicsEnsemble(n_state, len(action_low), cfg)
        self.agent = ActorCritic(n_state, action_low, action_high, cfg)
        self.optimizer = torch.optim.Adam(self.agent.parameters(), lr=cfg.learning_rate, eps=1e-5)
        self.lagrange = LagrangeMultiplier(cfg.lambda_init, cfg.lambda_lr)

    def fit_model(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                  rng: np.random.Generator) -> FitReport:
        """Step 1 of an epoch: (re)train the ensemble on every real transition so far."""
        return self.ensemble.fit(states, actions, next_states, rng)

    def train_policy(self, start_states: np.ndarray, task: ModelTask, steps: int, cost_limit: float,
                     on_iteration: Callable[[int, RolloutStats, float, dict], None] | None = None) -> None:
        """Step 2: ``cfg.iterations`` PPO-Lagrangian iterations, each on ``cfg.rollouts`` model rollouts of
        ``steps`` steps started from rows of ``start_states`` drawn at random. Per iteration: roll out, update
        lambda from the rollouts' mean cost against ``cost_limit``, update the policy and critics on the
        Lagrangian advantage. ``on_iteration(k, stats, lambda, losses)`` after each."""
        cfg = self.cfg
        pool = torch.as_tensor(start_states, dtype=torch.float32)
        for k in range(cfg.iterations):
            starts = pool[torch.randint(0, pool.shape[0], (cfg.rollouts,))]
            batch, stats = model_rollouts(self.ensemble, self.agent, task, starts, steps, cfg.gamma, cfg.gae_lambda)
            lam = self.lagrange.update(stats.mean_cost, cost_limit)
            losses = ppo_update(self.agent, self.optimizer, batch, lam, cfg)
            if on_iteration is not None:
                on_iteration(k, stats, lam, losses)

    def finite(self) -> bool:
        """Whether every learned parameter is finite (a diverged update makes the policy unusable)."""
        params = [*self.agent.parameters(), *self.ensemble.parameters(), self.lagrange.param]
        return all(bool(torch.all(torch.isfinite(p))) for p in params)

    # ------------------------------------------------------------------ checkpoints
    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        torch.save({"ensemble": self.ensemble.checkpoint_state(), "agent": self.agent.state_dict(),
                    "optimizer": self.optimizer.state_dict(), "lagrange": self.lagrange.state_dict()}, buf)
        return buf.getvalue()

    def load_bytes(self, data: bytes) -> None:
        d = torch.load(io.BytesIO(data), weights_only=True)
        self.ensemble.load_checkpoint_state(d["ensemble"])
        self.agent.load_state_dict(d["agent"])
        self.optimizer.load_state_dict(d["optimizer"])
        self.lagrange.load_state_dict(d["lagrange"])
