"""A learned reward r(s, a) for problems whose reward is the environment's own (``reward: env``).

SAC trains on the learned model, so it needs the reward of model transitions. When a problem card states a
reward expression that is used; when it says ``reward: env`` the reward is unknown like the dynamics and is
fitted from the real transitions' rewards with the sparse backend (same library and model selection as the
dynamics, see docs/models.md). The reward only steers learning: it is never part of a safety argument, so it
carries no error bound; its held-out accuracy is reported in ``meta``.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import sympy

from velm.errors import ModelError
from velm.expr import expr_to_text, parse_arith, symbol
from velm.model.config import SparseConfig
from velm.model.data import split
from velm.model.metrics import nrmse
from velm.model.sparse import fit_sparse

__all__ = ["LearnedReward", "learn_reward"]

log = logging.getLogger(__name__)


class LearnedReward:
    """r(s_t, a_t) as a sympy expression over the state and action names, with the interface of the card's
    reward function (``reset`` for the per-episode state it does not have, and
    ``reward(prev_s, a, next_s, cost)``)."""

    def __init__(self, state_names: tuple[str, ...], action_names: tuple[str, ...], expr: sympy.Expr,
                 meta: dict | None = None):
        self.state_names = tuple(state_names)
        self.action_names = tuple(action_names)
        self.expr = expr
        self.meta = dict(meta or {})
        syms = [symbol(n) for n in (*self.state_names, *self.action_names)]
        self._fn = sympy.lambdify(syms, [expr], modules="numpy", cse=True)

    def reset(self, batch_shape: tuple[int, ...] = (), mask: np.ndarray | None = None) -> None:
        """Nothing to reset (the learned reward has no per-episode flags)."""

    def __call__(self, prev_s: np.ndarray, a: np.ndarray, next_s: np.ndarray, cost: np.ndarray) -> np.ndarray:
        prev_s, a = np.asarray(prev_s, dtype=float), np.asarray(a, dtype=float)
        args = [prev_s[..., i] for i in range(prev_s.shape[-1])] + [a[..., j] for j in range(a.shape[-1])]
        with np.errstate(all="ignore"):
            r = self._fn(*args)[0]
        shape = np.broadcast_shapes(prev_s.shape[:-1], a.shape[:-1], np.shape(cost))
        out = np.broadcast_to(np.asarray(r, dtype=float), shape).copy()
        return np.where(np.isfinite(out), out, 0.0)

    def to_dict(self) -> dict[str, Any]:
        return {"format": "velm.LearnedReward/1", "state": list(self.state_names),
                "action": list(self.action_names), "expr": expr_to_text(self.expr), "meta": self.meta}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LearnedReward":
        if not isinstance(d, dict) or d.get("format") != "velm.LearnedReward/1":
            raise ModelError("not a velm learned-reward record (format velm.LearnedReward/1)")
        try:
            sn, an = tuple(d["state"]), tuple(d["action"])
            expr = parse_arith(d["expr"], [*sn, *an])
        except (KeyError, TypeError) as exc:
            raise ModelError(f"learned-reward record is missing a field: {exc}") from exc
        return cls(sn, an, expr, d.get("meta", {}))


def learn_reward(transitions: Any, card: Any, seed: int = 0, config: SparseConfig | None = None,
                 fit_fraction: float = 0.8) -> LearnedReward:
    """Fit r(s, a) to the rewards of ``transitions`` (a velm ``Transitions``) over ``card``'s names."""
    t0 = time.perf_counter()
    S = np.asarray(transitions.states, dtype=float)
    A = np.asarray(transitions.actions, dtype=float)
    R = np.asarray(transitions.rewards, dtype=float)
    good = np.all(np.isfinite(S), axis=1) & np.all(np.isfinite(A), axis=1) & np.isfinite(R)
    S, A, R = S[good], A[good], R[good]
    if len(R) < 20:
        raise ModelError(f"too few finite transitions to learn the reward from: {len(R)} (need 20)")
    sn = tuple(str(x) for x in card.state_names)
    an = tuple(str(x) for x in card.action_names)
    names = sn + an
    rng = np.random.default_rng(seed)
    fit_idx, hold_idx = split(len(R), fit_fraction, rng)
    X = np.hstack([S, A])
    cfg = config or SparseConfig(rational=False)
    fit = fit_sparse(X[fit_idx], R[fit_idx, None], names, len(sn), cfg, rng)[0]
    expr = parse_arith(expr_to_text(fit.increment), list(names))
    reward = LearnedReward(sn, an, expr)
    pred = reward(S[hold_idx], A[hold_idx], S[hold_idx], np.zeros(len(hold_idx)))
    score = float(nrmse(pred[:, None], R[hold_idx, None])[0])
    reward.meta = {"backend": "sparse", "n_fit": int(fit_idx.size), "n_holdout": int(hold_idx.size),
                   "nrmse_holdout": score, "terms": fit.n_terms, "seconds": round(time.perf_counter() - t0, 3)}
    log.info("learned the reward from %d transitions: held-out NRMSE %.3g, %d terms", len(R), score, fit.n_terms)
    return reward
