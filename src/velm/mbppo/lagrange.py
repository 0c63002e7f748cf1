"""The Lagrange multiplier of PPO-Lagrangian: projected gradient ascent on the constraint violation.

The policy maximises the Lagrangian ``J_r - lambda * (J_c - d)``; lambda >= 0 follows the gradient of the
Lagrangian with respect to lambda, ``-(J_c - d)`` for the minimiser, with Adam (the reference's optimiser and
learning rate), and is projected back onto lambda >= 0 after every step. So lambda rises while the measured
cost J_c exceeds the limit d and falls while it stays below (after the few steps Adam's momentum carries it on
when the sign of J_c - d flips), down to exactly 0 (the reference parametrises
lambda = softplus(p), which never reaches 0 and keeps penalising a policy that meets its limit)."""

from __future__ import annotations

import copy

import torch

__all__ = ["LagrangeMultiplier"]


class LagrangeMultiplier:
    """lambda >= 0 and its Adam optimiser; :meth:`update` takes one step from a measured cost."""

    def __init__(self, init: float, lr: float):
        self.param = torch.nn.Parameter(torch.tensor(float(init)))
        self.optimizer = torch.optim.Adam([self.param], lr=lr)

    @property
    def value(self) -> float:
        return float(self.param.detach())

    def update(self, measured_cost: float, limit: float) -> float:
        """One ascent step on ``lambda * (measured_cost - limit)``, then the projection onto lambda >= 0;
        returns the new lambda."""
        loss = -self.param * (float(measured_cost) - float(limit))
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            self.param.clamp_(min=0.0)
        return self.value

    def state_dict(self) -> dict:
        """A copy of lambda and Adam's moments (later updates do not change it)."""
        return {"param": self.param.detach().clone(), "optimizer": copy.deepcopy(self.optimizer.state_dict())}

    def load_state_dict(self, d: dict) -> None:
        with torch.no_grad():
            self.param.copy_(d["param"])
        self.optimizer.load_state_dict(d["optimizer"])
