"""Is the model still valid on new real data? (paper Section 4: re-learn only when it is not)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from velm.errors import ModelError
from velm.model.data import as_arrays, on_clip_bound
from velm.model.symbolic import SymbolicModel

__all__ = ["ValidityReport", "validity", "needs_relearn"]


@dataclass(frozen=True)
class ValidityReport:
    """How many new transitions fall outside F(s, a) = f(s, a) + [-eps, eps]."""

    n: int  # transitions checked
    outside_per_dim: np.ndarray  # (n_state,) counts
    outside: int  # transitions outside F in at least one dimension
    n_skipped: int  # rows left out: non-finite, or successor on the state-clip bound
    delta: float | None  # the model's delta_M (per-step probability of leaving F it claims)

    @property
    def fraction_per_dim(self) -> np.ndarray:
        return self.outside_per_dim / max(self.n, 1)

    @property
    def fraction(self) -> float:
        return self.outside / max(self.n, 1)

    def to_dict(self) -> dict:
        return {
            "n": self.n, "outside": self.outside, "fraction": self.fraction,
            "outside_per_dim": [int(x) for x in self.outside_per_dim],
            "fraction_per_dim": [float(x) for x in self.fraction_per_dim],
            "n_skipped": self.n_skipped, "delta": self.delta,
        }


def validity(model: SymbolicModel, transitions: Any, card: Any | None = None) -> ValidityReport:
    """Count the new transitions outside F, per dimension and overall. Rows with NaN/inf, and (given the
    card) rows whose successor sits on the state-clip bound, are skipped and counted in ``n_skipped``."""
    data = as_arrays(transitions, model.n_state, model.n_action)
    ok = (
        np.all(np.isfinite(data.states), axis=1)
        & np.all(np.isfinite(data.actions), axis=1)
        & np.all(np.isfinite(data.next_states), axis=1)
    )
    if card is not None:
        ok &= ~on_clip_bound(data.next_states, getattr(card, "state_clip_low", None), getattr(card, "state_clip_high", None))
    d = data.subset(np.flatnonzero(ok))
    if len(d) == 0:
        return ValidityReport(0, np.zeros(model.n_state, dtype=int), 0, int((~ok).sum()), model.delta)
    inside = model.contains(d.states, d.actions, d.next_states)  # NaN predictions compare False: outside
    out_dim = (~inside).sum(axis=0).astype(int)
    out_any = int((~inside).any(axis=1).sum())
    return ValidityReport(len(d), out_dim, out_any, int((~ok).sum()), model.delta)


def needs_relearn(report: ValidityReport, tolerance: float = 0.0, confidence: float = 0.95) -> bool:
    """True when the new data contradicts the model's claim ``P(s' not in F) <= delta_M``.

    The outside count is compared with a one-sided binomial upper limit: relearn when
    ``outside > n * (delta_M + tolerance) + z * sqrt(n * p * (1 - p))`` with ``p = delta_M + tolerance``
    and z the normal quantile of ``confidence`` (``confidence=0`` drops the sampling slack: any excess over
    n * p triggers). A model without a stated delta is held to ``p = tolerance``. No data: no relearn.
    """
    if tolerance < 0 or not 0.0 <= confidence < 1.0:
        raise ModelError("needs_relearn: tolerance must be >= 0 and confidence in [0, 1)")
    if report.n == 0:
        return False
    p = min(1.0, (report.delta or 0.0) + tolerance)
    z = 0.0 if confidence == 0 else _normal_quantile(confidence)
    limit = report.n * p + z * math.sqrt(report.n * p * (1.0 - p))
    return report.outside > limit


def _normal_quantile(q: float) -> float:
    from scipy.stats import norm

    return float(norm.ppf(q))
