"""The error bound eps of F(s, a) = f(s, a) + [-eps, eps], with a stated confidence.

Scenario (order-statistics) argument, per state dimension i: let r_1..r_N be the absolute held-out residuals
|s'_i - f_i(s, a)| of N held-out transitions, exchangeable with a fresh one and not used for fitting f. For
any delta, the probability that all N of them lie below the (1 - delta) quantile q of the residual
distribution is (1 - delta)^N <= exp(-delta N). Choosing delta_i = ln(n / beta) / N makes that probability
at most beta / n, so with confidence at least 1 - beta / n,

    P_fresh( |s'_i - f_i(s, a)| > max_k r_k ) <= delta_i ,

and eps_i = inflation * max_k r_k >= max_k r_k only makes the event rarer. A union bound over the n
dimensions gives, with confidence at least 1 - beta over the held-out draw, for all dimensions at once,

    P_fresh( s' not in F(s, a) ) <= delta_M = min(1, n * ln(n / beta) / N).

delta_M is the per-step probability of leaving F that Theorem 1 needs; it is what the model stores as
``delta`` (``confidence`` = 1 - beta). The guarantee is about transitions drawn like the held-out ones (the
state-action distribution of the collected data); it says nothing about states the data never visited.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from velm.errors import ModelError

__all__ = ["ErrorBound", "scenario_bound", "delta_for"]


@dataclass(frozen=True)
class ErrorBound:
    eps: np.ndarray  # (n,) the bound stored in the model
    max_residual: np.ndarray  # (n,) max held-out |residual|
    n_holdout: int
    delta_dim: float  # per-dimension probability of exceeding eps_i
    delta: float  # delta_M, all dimensions together (union bound)
    confidence: float  # 1 - beta, jointly for all dimensions
    beta: float


def delta_for(n_holdout: int, n_dims: int, beta: float) -> tuple[float, float]:
    """(per-dimension delta, delta_M) for ``n_holdout`` held-out samples, ``n_dims`` dimensions, risk beta."""
    if n_holdout < 1:
        raise ModelError("the error bound needs at least one held-out transition")
    d = math.log(n_dims / beta) / n_holdout
    return min(1.0, d), min(1.0, n_dims * d)


def scenario_bound(residuals: np.ndarray, beta: float, inflation: float, floor: np.ndarray | float = 0.0) -> ErrorBound:
    """The bound from held-out residuals (shape (N, n)); see the module docstring for the statement."""
    residuals = np.abs(np.asarray(residuals, dtype=float))
    if residuals.ndim != 2 or residuals.shape[0] == 0:
        raise ModelError(f"residuals must have shape (N, n) with N >= 1, got {residuals.shape}")
    if not np.all(np.isfinite(residuals)):
        raise ModelError("held-out residuals contain NaN or inf: the model is not finite on the data")
    if inflation < 1.0:
        raise ModelError(f"inflation must be >= 1, got {inflation}")
    N, n = residuals.shape
    max_res = residuals.max(axis=0)
    eps = np.maximum(inflation * max_res, np.broadcast_to(np.asarray(floor, dtype=float), (n,)))
    # never below the largest held-out residual, whatever the float rounding of the product did
    eps = np.where(eps < max_res, np.nextafter(max_res, np.inf), eps)
    d_dim, d_all = delta_for(N, n, beta)
    return ErrorBound(eps, max_res, N, d_dim, d_all, 1.0 - beta, beta)
