"""PPO-Lagrangian: a Gaussian policy with a reward value head and a cost value head, and its clipped update on
the Lagrangian advantage (CleanRL's PPO, with the cost critic and the multiplier of safety-starter-agents).

The policy acts in the action box scaled to [-1, 1] (:meth:`ActorCritic.to_action` maps back and clips) on
states standardised by fixed scales (set once from the first real data). The update's advantage is
``(A_r - lambda * A_c) / (1 + lambda)`` with the reward advantages standardised and the cost advantages centred.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from velm.mbppo.config import MBPPOConfig

__all__ = ["ActorCritic", "PPOBatch", "ppo_update", "gae"]


def _mlp(n_in: int, hidden: tuple[int, ...], n_out: int, out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip((n_in, *hidden[:-1]), hidden):
        layers += [_ortho(nn.Linear(a, b), np.sqrt(2.0)), nn.Tanh()]
    layers.append(_ortho(nn.Linear(hidden[-1], n_out), out_gain))
    return nn.Sequential(*layers)


def _ortho(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class ActorCritic(nn.Module):
    """Policy mean, state-independent log standard deviation, reward value V and cost value V_c."""

    def __init__(self, n_state: int, action_low: np.ndarray, action_high: np.ndarray, cfg: MBPPOConfig):
        super().__init__()
        m = len(action_low)
        hidden = tuple(cfg.policy_hidden)
        self.actor = _mlp(n_state, hidden, m, 0.01)
        self.value = _mlp(n_state, hidden, 1, 1.0)
        self.cost_value = _mlp(n_state, hidden, 1, 1.0)
        self.log_std = nn.Parameter(torch.full((m,), float(cfg.init_log_std)))
        low, high = (torch.as_tensor(np.asarray(v, float), dtype=torch.float32) for v in (action_low, action_high))
        self.register_buffer("a_mid", (high + low) / 2)
        self.register_buffer("a_half", (high - low) / 2)
        self.register_buffer("a_low", low)
        self.register_buffer("a_high", high)
        self.register_buffer("obs_mean", torch.zeros(n_state))
        self.register_buffer("obs_std", torch.ones(n_state))

    def set_state_scales(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.obs_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.obs_std.copy_(torch.as_tensor(np.maximum(std, 1e-6), dtype=torch.float32))

    def _z(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.obs_mean) / self.obs_std

    def dist(self, s: torch.Tensor) -> Normal:
        return Normal(self.actor(self._z(s)), self.log_std.exp().expand(s.shape[0], -1))

    def values(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self._z(s)
        return self.value(z).squeeze(-1), self.cost_value(z).squeeze(-1)

    def to_action(self, u: torch.Tensor) -> torch.Tensor:
        """The action in the box of the scaled action ``u`` (clipped to the box)."""
        return torch.clamp(self.a_mid + self.a_half * u, self.a_low, self.a_high)

    @torch.no_grad()
    def act(self, state: np.ndarray) -> np.ndarray:
        """A sampled action for one real state (exploration with the stochastic policy)."""
        s = torch.as_tensor(np.asarray(state, float), dtype=torch.float32).unsqueeze(0)
        return self.to_action(self.dist(s).sample())[0].double().numpy()


@dataclass
class PPOBatch:
    """Flattened model transitions of one iteration with their advantages and value targets."""

    states: torch.Tensor
    actions: torch.Tensor        # scaled actions u (before the box)
    logprobs: torch.Tensor
    adv_reward: torch.Tensor
    adv_cost: torch.Tensor
    ret_reward: torch.Tensor
    ret_cost: torch.Tensor


def gae(rewards: torch.Tensor, values: torch.Tensor, last_value: torch.Tensor, gamma: float, lam: float
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, value targets) of [steps, batch] rewards on truncated rollouts (no terminations: the
    value after the last step bootstraps the tail)."""
    steps = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(steps)):
        nxt = last_value if t == steps - 1 else values[t + 1]
        delta = rewards[t] + gamma * nxt - values[t]
        running = delta + gamma * lam * running
        adv[t] = running
    return adv, adv + values


def ppo_update(agent: ActorCritic, optimizer: torch.optim.Optimizer, batch: PPOBatch, lam: float,
               cfg: MBPPOConfig) -> dict:
    """``cfg.update_epochs`` passes of clipped PPO over ``batch`` in ``cfg.minibatches`` minibatches, on the
    Lagrangian advantage with multiplier ``lam``; returns the last minibatch's losses."""
    adv_r = (batch.adv_reward - batch.adv_reward.mean()) / (batch.adv_reward.std() + 1e-8)
    adv_c = batch.adv_cost - batch.adv_cost.mean()
    adv = (adv_r - lam * adv_c) / (1.0 + lam)
    n = batch.states.shape[0]
    size = max(1, n // cfg.minibatches)
    stats: dict = {}
    for _ in range(cfg.update_epochs):
        perm = torch.randperm(n)
        for start in range(0, n, size):
            mb = perm[start:start + size]
            dist = agent.dist(batch.states[mb])
            logp = dist.log_prob(batch.actions[mb]).sum(-1)
            ratio = (logp - batch.logprobs[mb]).exp()
            a = adv[mb]
            pg_loss = torch.max(-a * ratio, -a * torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip)).mean()
            v, vc = agent.values(batch.states[mb])
            v_loss = 0.5 * ((v - batch.ret_reward[mb]) ** 2).mean()
            vc_loss = 0.5 * ((vc - batch.ret_cost[mb]) ** 2).mean()
            entropy = dist.entropy().sum(-1).mean()
            loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * (v_loss + vc_loss)
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
            optimizer.step()
            stats = {"pg_loss": pg_loss.item(), "v_loss": v_loss.item(), "vc_loss": vc_loss.item(),
                     "entropy": entropy.item()}
    return stats
