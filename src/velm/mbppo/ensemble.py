"""An ensemble of neural dynamics models: small MLPs that predict the state change s' - s from (s, a).

All members live in one module whose layers hold a weight per member (a batched matrix product steps them
together). Inputs and outputs are standardised by the fit split's means and standard deviations. :meth:`fit`
splits the real transitions into a fit and a held-out part, trains every member on the fit part (each in its
own minibatch order, from its own initial weights) and reports the held-out error; a later :meth:`fit` continues
from the current weights on all the data gathered so far, as the reference retrains its models as data grows.
A transition's part depends on its position in the (append-only) data alone, so a transition held out once is
held out in every later fit: the warm-started members never trained on what measures them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from velm.errors import ModelError
from velm.mbppo.config import MBPPOConfig

__all__ = ["DynamicsEnsemble", "FitReport", "holdout_mask"]

#: minimum standard deviation of a standardised column (a constant column is only centred)
_MIN_STD = 1e-6
#: the fractional parts of k * (golden ratio) spread evenly over [0, 1) for any prefix of k = 0, 1, 2, ...
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def holdout_mask(n: int, fraction: float) -> np.ndarray:
    """Which of the first ``n`` transitions are held out: about ``fraction`` of them, spread evenly over the
    data, and the same ones for every longer prefix."""
    return np.modf(np.arange(n) * _GOLDEN)[0] < fraction


@dataclass
class FitReport:
    """The ensemble's error on the held-out real transitions after one :meth:`DynamicsEnsemble.fit`.

    ``holdout_nmse``: per member, the mean squared error of the predicted state change in standardised units
    (mean over state dimensions; 1.0 is the error of predicting the mean change, 0 a perfect model);
    ``holdout_rmse``: per state dimension, the root mean squared error of the next state in the state's own
    units, of the members' mean prediction."""

    holdout_nmse: list[float]
    holdout_rmse: list[float]
    fit_loss: float
    n_fit: int
    n_holdout: int
    seconds: float

    @property
    def mean_nmse(self) -> float:
        return float(np.mean(self.holdout_nmse))

    def as_dict(self) -> dict:
        return {"holdout_nmse": self.holdout_nmse, "mean_holdout_nmse": self.mean_nmse,
                "holdout_rmse": self.holdout_rmse, "fit_loss": self.fit_loss, "n_fit": self.n_fit,
                "n_holdout": self.n_holdout, "seconds": self.seconds}


class _EnsembleMLP(nn.Module):
    """``members`` MLPs of the same shape (SiLU hidden units) applied to a [members, batch, in] input."""

    def __init__(self, n_in: int, n_out: int, hidden: tuple[int, ...], members: int):
        super().__init__()
        sizes = [n_in, *hidden, n_out]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(a)        # nn.Linear's default initialisation, drawn per member
            self.weights.append(nn.Parameter(torch.empty(members, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, b).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = nn.functional.silu(x)
        return x


class DynamicsEnsemble(nn.Module):
    """``cfg.ensemble_size`` models of s' - s over ``n_state`` states and ``n_action`` actions."""

    def __init__(self, n_state: int, n_action: int, cfg: MBPPOConfig):
        super().__init__()
        self.n_state, self.n_action, self.cfg = n_state, n_action, cfg
        self.members = cfg.ensemble_size
        self.net = _EnsembleMLP(n_state + n_action, n_state, tuple(cfg.model_hidden), self.members)
        self.register_buffer("in_mean", torch.zeros(n_state + n_action))
        self.register_buffer("in_std", torch.ones(n_state + n_action))
        self.register_buffer("out_mean", torch.zeros(n_state))
        self.register_buffer("out_std", torch.ones(n_state))
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.model_lr)

    # ------------------------------------------------------------------ learning
    def fit(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
            rng: np.random.Generator) -> FitReport:
        """Train on the transitions (minibatch orders drawn with ``rng``), except the held-out ones of
        :func:`holdout_mask`, and report the error on those."""
        t0 = time.perf_counter()
        X = np.hstack([np.asarray(states, float), np.asarray(actions, float)])
        Y = np.asarray(next_states, float) - np.asarray(states, float)
        S = np.asarray(states, float)
        good = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(Y), axis=1)
        held = holdout_mask(len(X), self.cfg.holdout_fraction)
        hold, fit = np.flatnonzero(good & held), np.flatnonzero(good & ~held)
        if len(hold) < 1 or len(fit) < 2:
            raise ModelError("too few finite real transitions to learn the dynamics ensemble from: "
                             f"{int(good.sum())}")
        self._set_scales(X[fit], Y[fit])
        x_fit, y_fit = self._scale_in(X[fit]), self._scale_out(Y[fit])
        n, bs = len(fit), min(self.cfg.model_batch_size, len(fit))
        loss = torch.tensor(float("nan"))
        for _ in range(self.cfg.model_epochs):
            order = np.stack([rng.permutation(n) for _ in range(self.members)])   # each member its own order
            for start in range(0, n - bs + 1, bs):
                idx = torch.as_tensor(order[:, start:start + bs])
                loss = nn.functional.mse_loss(self.net(x_fit[idx]), y_fit[idx])
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
        with torch.no_grad():
            x_hold = self._scale_in(X[hold]).expand(self.members, -1, -1)
            pred = self.net(x_hold)                                        # [members, holdout, n_state]
            nmse = ((pred - self._scale_out(Y[hold])) ** 2).mean(dim=(1, 2))
            mean_next = S[hold] + self._unscale_out(pred.mean(dim=0)).numpy()
        rmse = np.sqrt(np.mean((mean_next - (S[hold] + Y[hold])) ** 2, axis=0))
        return FitReport([float(v) for v in nmse], [float(v) for v in rmse], float(loss.detach()), int(n),
                         len(hold), time.perf_counter() - t0)

    def _set_scales(self, X: np.ndarray, Y: np.ndarray) -> None:
        self.in_mean.copy_(torch.as_tensor(X.mean(axis=0)))
        self.in_std.copy_(torch.as_tensor(np.maximum(X.std(axis=0), _MIN_STD)))
        self.out_mean.copy_(torch.as_tensor(Y.mean(axis=0)))
        self.out_std.copy_(torch.as_tensor(np.maximum(Y.std(axis=0), _MIN_STD)))

    def _scale_in(self, X) -> torch.Tensor:
        return (torch.as_tensor(X, dtype=torch.float32) - self.in_mean) / self.in_std

    def _scale_out(self, Y) -> torch.Tensor:
        return (torch.as_tensor(Y, dtype=torch.float32) - self.out_mean) / self.out_std

    def _unscale_out(self, Z: torch.Tensor) -> torch.Tensor:
        return Z * self.out_std + self.out_mean

    # ------------------------------------------------------------------ prediction
    @torch.no_grad()
    def predict(self, states: torch.Tensor, actions: torch.Tensor, member: torch.Tensor) -> torch.Tensor:
        """Next states [batch, n_state] of ``states`` [batch, n_state] under ``actions`` [batch, n_action],
        row i predicted by ensemble member ``member[i]``."""
        x = self._scale_in(torch.cat([states, actions], dim=-1)).expand(self.members, -1, -1)
        delta = self._unscale_out(self.net(x))                            # [members, batch, n_state]
        return states + delta[member, torch.arange(states.shape[0])]

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_state(self) -> dict:
        return {"module": self.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_checkpoint_state(self, d: dict) -> None:
        self.load_state_dict(d["module"])
        self.optimizer.load_state_dict(d["optimizer"])
