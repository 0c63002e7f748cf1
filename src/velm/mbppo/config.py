"""The settings of the MBPPO-Lagrangian baseline (``mbppo_lag.<key>`` of a training configuration)."""

from __future__ import annotations

from dataclasses import dataclass

from velm.errors import ConfigError

__all__ = ["MBPPOConfig"]


@dataclass(frozen=True)
class MBPPOConfig:
    """Ensemble, PPO-Lagrangian and cost-limit settings.

    The cost limit is scaled to each benchmark's horizon H: ``cost_limit`` unsafe steps per
    ``cost_limit_horizon`` real steps (the reference's 18 per 750-step episode) is a per-step budget, and a real
    episode may cost ``cost_limit * H / cost_limit_horizon``. The policy trains on model rollouts of
    ``round(beta * H)`` steps, whose cost limit is the same fraction ``beta`` of the episode's (see
    :meth:`episode_cost_limit`, :meth:`rollout_steps`, :meth:`rollout_cost_limit`)."""

    # the cost limit
    cost_limit: float = 18.0             #: unsafe steps allowed per ``cost_limit_horizon`` real steps
    cost_limit_horizon: int = 750        #: the episode length ``cost_limit`` is stated for (the reference's)
    beta: float = 0.5                    #: model rollout length and its cost limit, as a fraction of the horizon
    lambda_lr: float = 5e-2              #: Adam learning rate of the Lagrange multiplier (the reference's)
    lambda_init: float = 0.0             #: the multiplier's starting value
    # the ensemble of dynamics models
    ensemble_size: int = 5               #: members; a model rollout draws one at random per step
    model_hidden: tuple[int, ...] = (128, 128)
    model_lr: float = 1e-3
    model_epochs: int = 40               #: passes over the fit split per epoch (warm-started from the last epoch)
    model_batch_size: int = 256
    holdout_fraction: float = 0.2        #: real transitions held out to measure the ensemble's error
    # PPO on model rollouts
    iterations: int = 40                 #: PPO iterations per epoch, each on a fresh batch of model rollouts
    rollouts: int = 32                   #: model rollouts per iteration, started from real states
    policy_hidden: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4          #: policy, value and cost-value networks (one Adam)
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    update_epochs: int = 10
    minibatches: int = 4
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    init_log_std: float = -0.5           #: of the Gaussian policy, in units of half the action box

    def __post_init__(self) -> None:
        for k in ("cost_limit_horizon", "ensemble_size", "model_epochs", "model_batch_size", "iterations",
                  "rollouts", "update_epochs", "minibatches"):
            if not getattr(self, k) >= 1:
                raise ConfigError(f"mbppo_lag.{k} must be at least 1, got {getattr(self, k)}")
        for k in ("lambda_lr", "model_lr", "learning_rate", "clip", "max_grad_norm"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"mbppo_lag.{k} must be positive, got {getattr(self, k)}")
        for k in ("cost_limit", "lambda_init", "ent_coef", "vf_coef"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"mbppo_lag.{k} must be >= 0, got {getattr(self, k)}")
        if not 0.0 < self.beta <= 1.0:
            raise ConfigError(f"mbppo_lag.beta must be in (0, 1] (a fraction of the horizon), got {self.beta}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ConfigError(f"mbppo_lag.holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        for k in ("gamma", "gae_lambda"):
            if not 0.0 < getattr(self, k) <= 1.0:
                raise ConfigError(f"mbppo_lag.{k} must be in (0, 1], got {getattr(self, k)}")
        for k in ("model_hidden", "policy_hidden"):
            if not getattr(self, k) or any(h < 1 for h in getattr(self, k)):
                raise ConfigError(f"mbppo_lag.{k} must be positive layer sizes, got {getattr(self, k)}")

    def episode_cost_limit(self, horizon: int) -> float:
        """Unsafe steps a real episode of ``horizon`` steps may have: the per-step budget times the horizon."""
        return self.cost_limit * horizon / self.cost_limit_horizon

    def rollout_steps(self, horizon: int) -> int:
        """Steps of one model rollout: ``beta`` of the horizon, at least one."""
        return max(1, round(self.beta * horizon))

    def rollout_cost_limit(self, horizon: int) -> float:
        """Unsafe steps a model rollout may have: its steps times the per-step budget (``beta`` of the episode's
        limit, up to the rounding of the rollout length)."""
        return self.cost_limit * self.rollout_steps(horizon) / self.cost_limit_horizon
