"""Truncated rollouts of the policy in the learned ensemble, from real states, with the card's reward and cost.

Each step draws one ensemble member per rollout at random (the reference's choice), predicts the next state,
clips it to the card's state box when the card has one, and scores it: cost 1 when the card's safety formula is
false at the predicted state (or the prediction diverged, which then keeps the previous state), and the card's
reward (or the learned reward of a card whose reward is the environment's own). Sticky reward flags start at 0
in every rollout: a rollout starts mid-episode, and the flags of the real episode it starts from are not kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from velm.mbppo.ensemble import DynamicsEnsemble
from velm.mbppo.ppo import ActorCritic, PPOBatch, gae
from velm.model.env import DIVERGED   # beyond it a predicted state left any region a model was fitted on

__all__ = ["ModelTask", "model_rollouts", "RolloutStats"]


@dataclass
class ModelTask:
    """What a model rollout scores with: the safety formula, the reward and the state clipping of the card."""

    spec: Any                       # velm.spec.Spec over the state names
    reward_fn: Any                  # reset(batch) and reward_fn(prev_s, a, next_s, cost), numpy
    clip_low: np.ndarray | None = None
    clip_high: np.ndarray | None = None


@dataclass
class RolloutStats:
    mean_return: float              # undiscounted model return per rollout
    mean_cost: float                # unsafe model steps per rollout (what the multiplier is updated with)
    diverged: int                   # predictions that left the region (held at the previous state)


def model_rollouts(ensemble: DynamicsEnsemble, agent: ActorCritic, task: ModelTask, starts: torch.Tensor,
                   steps: int, gamma: float, lam: float) -> tuple[PPOBatch, RolloutStats]:
    """Roll the stochastic policy out for ``steps`` model steps from each row of ``starts`` [rollouts, n]."""
    n_roll = starts.shape[0]
    S_, U_, L_, R_, C_, V_, VC_ = [], [], [], [], [], [], []
    s = starts.to(torch.float32)
    task.reward_fn.reset((n_roll,))
    diverged = 0
    with torch.no_grad():
        for _ in range(steps):
            dist = agent.dist(s)
            u = dist.sample()
            a = agent.to_action(u)
            member = torch.randint(0, ensemble.members, (n_roll,))
            s2 = ensemble.predict(s, a, member)
            if task.clip_low is not None:
                s2 = torch.clamp(s2, torch.as_tensor(task.clip_low, dtype=torch.float32),
                                 torch.as_tensor(task.clip_high, dtype=torch.float32))
            bad = ~torch.all(torch.isfinite(s2) & (s2.abs() <= DIVERGED), dim=-1)
            diverged += int(bad.sum())
            s2 = torch.where(bad[:, None], s, s2)
            s2_np = s2.double().numpy()
            cost = (~np.asarray(task.spec.holds(s2_np), dtype=bool) | bad.numpy()).astype(float)
            reward = task.reward_fn(s.double().numpy(), a.double().numpy(), s2_np, cost)
            v, vc = agent.values(s)
            S_.append(s)
            U_.append(u)
            L_.append(dist.log_prob(u).sum(-1))
            R_.append(torch.as_tensor(np.nan_to_num(reward, nan=0.0), dtype=torch.float32))
            C_.append(torch.as_tensor(cost, dtype=torch.float32))
            V_.append(v)
            VC_.append(vc)
            s = s2
        last_v, last_vc = agent.values(s)
    rewards, costs = torch.stack(R_), torch.stack(C_)
    adv_r, ret_r = gae(rewards, torch.stack(V_), last_v, gamma, lam)
    adv_c, ret_c = gae(costs, torch.stack(VC_), last_vc, gamma, lam)
    flat = lambda x: x.reshape(steps * n_roll, *x.shape[2:])  # noqa: E731
    batch = PPOBatch(flat(torch.stack(S_)), flat(torch.stack(U_)), flat(torch.stack(L_)), flat(adv_r),
                     flat(adv_c), flat(ret_r), flat(ret_c))
    stats = RolloutStats(float(rewards.sum(0).mean()), float(costs.sum(0).mean()), diverged)
    return batch, stats
