"""SPICE's model: multivariate adaptive regression splines of degree 1 (Friedman 1991), written here.

The basis is an intercept, linear terms ``z_j`` and hinges ``max(0, z_j - c)`` / ``max(0, c - z_j)`` of the
standardised inputs ``z = (x - mean) / std`` (x = state and action); the outputs (the next state) are
standardised too and share one basis. The forward pass adds, greedily, the linear term or hinge pair that
reduces the residual sum of squares most (candidate knots every ``min_span`` sorted points, none within
``min_span`` points of either end), until ``max_terms`` or a gain in R^2 below ``threshold``; the backward pass
removes terms one at a time (the removal that keeps the residual smallest) and keeps the subset of least
generalised cross-validation error, ``RSS / (n (1 - C/n)^2)`` with ``C = terms + penalty (terms - 1) / 2``.

Error bound per state dimension (:attr:`MarsModel.bound`): the largest absolute residual over the fitted
transitions *and* the held-out ones (``holdout_fraction`` of them, never fitted), plus
``bound_slack * sqrt(chi2_q(n))`` in standardised units, scaled back by the output's standard deviation. The
reference code takes the training residuals only, which held-out transitions exceed (docs/baselines.md).

:meth:`MarsModel.local_linear` gives SPICE's local linear model at (s, a): the hinges active there give
``s' ~ A s + B a + c``; its ``eps`` is the bound widened by how far the action hinges can bend away from that
plane anywhere in the action box, so that one linear model covers every admissible action at s.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from velm.errors import ModelError
from velm.spice.config import SpiceConfig

__all__ = ["MarsModel", "LocalLinear", "fit_mars", "CONST", "LINEAR", "HINGE_UP", "HINGE_DOWN"]

#: term kinds: (kind, input index, knot) with the knot in standardised units
CONST, LINEAR, HINGE_UP, HINGE_DOWN = 0, 1, 2, 3
#: candidate knots per input at most (evenly thinned beyond), to bound the forward pass's cost
_MAX_KNOTS = 100
_TINY = 1e-12


@dataclass(frozen=True)
class LocalLinear:
    """``s' in A s + B a + c + [-eps, eps]`` (per state dimension), valid at one state for every action."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    eps: np.ndarray


def _column(Z: np.ndarray, term: tuple[int, int, float]) -> np.ndarray:
    kind, j, knot = term
    if kind == CONST:
        return np.ones(Z.shape[:-1])
    z = Z[..., j]
    if kind == LINEAR:
        return z
    return np.maximum(0.0, z - knot) if kind == HINGE_UP else np.maximum(0.0, knot - z)


def _basis(Z: np.ndarray, terms: Sequence[tuple[int, int, float]]) -> np.ndarray:
    return np.stack([_column(Z, t) for t in terms], axis=-1)


def _knots(z: np.ndarray, min_span: int) -> np.ndarray:
    v = np.sort(z)
    n = len(v)
    cand = np.unique(v[min_span:n - min_span:min_span]) if n > 2 * min_span else np.empty(0)
    cand = cand[(cand > v[0]) & (cand < v[-1])]
    if len(cand) > _MAX_KNOTS:
        cand = cand[np.linspace(0, len(cand) - 1, _MAX_KNOTS).round().astype(int)]
    return cand


def _orthonormal(Q: np.ndarray, c: np.ndarray) -> np.ndarray | None:
    """``c`` made orthogonal to the columns of Q and normalised (None: it lies in their span)."""
    w = c - Q @ (Q.T @ c)
    w = w - Q @ (Q.T @ w)
    norm = float(np.linalg.norm(w))
    return None if norm <= 1e-9 * max(1.0, float(np.linalg.norm(c))) else w / norm


def _forward(Z: np.ndarray, Y: np.ndarray, max_terms: int, min_span: int, threshold: float) -> list:
    n, d = Z.shape
    terms: list[tuple[int, int, float]] = [(CONST, -1, 0.0)]
    Q = np.ones((n, 1)) / np.sqrt(n)
    R = Y - Q @ (Q.T @ Y)
    total = float(np.sum(R * R))
    knots = [_knots(Z[:, j], min_span) for j in range(d)]
    while len(terms) < max_terms and total > 0:
        best_gain, best_new = 0.0, []
        for j in range(d):
            if (LINEAR, j, 0.0) not in terms:
                w = Z[:, j] - Q @ (Q.T @ Z[:, j])
                g = float(w @ w)
                if g > _TINY * n:
                    gain = float(np.sum((w @ R) ** 2) / g)
                    if gain > best_gain:
                        best_gain, best_new = gain, [(LINEAR, j, 0.0)]
            K = knots[j]
            if not len(K):
                continue
            C1 = np.maximum(0.0, Z[:, j, None] - K[None, :])
            C2 = np.maximum(0.0, K[None, :] - Z[:, j, None])
            W1 = C1 - Q @ (Q.T @ C1)
            W2 = C2 - Q @ (Q.T @ C2)
            g11, g22, g12 = np.sum(W1 * W1, 0), np.sum(W2 * W2, 0), np.sum(W1 * W2, 0)
            b1, b2 = W1.T @ R, W2.T @ R                       # (knots, outputs)
            s11, s22, s12 = np.sum(b1 * b1, 1), np.sum(b2 * b2, 1), np.sum(b1 * b2, 1)
            det = g11 * g22 - g12 * g12
            with np.errstate(all="ignore"):
                one1 = np.where(g11 > _TINY * n, s11 / g11, 0.0)
                one2 = np.where(g22 > _TINY * n, s22 / g22, 0.0)
                pair = np.where(det > 1e-8 * g11 * g22, (g22 * s11 - 2 * g12 * s12 + g11 * s22) / det, -1.0)
            room = len(terms) + 2 <= max_terms
            for k in range(len(K)):
                options = [(one1[k], [(HINGE_UP, j, float(K[k]))]), (one2[k], [(HINGE_DOWN, j, float(K[k]))])]
                if room and pair[k] > 0:
                    options.append((pair[k], [(HINGE_UP, j, float(K[k])), (HINGE_DOWN, j, float(K[k]))]))
                for gain, new in options:
                    if gain > best_gain * (1 + 1e-12) and not any(t in terms for t in new):
                        best_gain, best_new = float(gain), new
        if not best_new or best_gain / total < threshold:
            break
        for t in best_new:
            q = _orthonormal(Q, _column(Z, t))
            if q is None:
                continue
            Q = np.hstack([Q, q[:, None]])
            R = R - np.outer(q, q @ R)
            terms.append(t)
    return terms


def _gcv(rss: float, n: int, m_terms: int, penalty: float) -> float:
    c = m_terms + penalty * (m_terms - 1) / 2.0
    return float("inf") if c >= n else rss / (n * (1.0 - c / n) ** 2)


def _lstsq(B: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, float]:
    coef, *_ = np.linalg.lstsq(B, Y, rcond=None)
    r = Y - B @ coef
    return coef, float(np.sum(r * r))


def _backward(Z: np.ndarray, Y: np.ndarray, terms: list, penalty: float) -> tuple[list, np.ndarray]:
    n = len(Z)
    B = _basis(Z, terms)
    current = list(range(len(terms)))
    _, rss = _lstsq(B, Y)
    best, best_gcv = list(current), _gcv(rss, n, len(current), penalty)
    while len(current) > 1:
        trials = []
        for k in current[1:]:                   # never the intercept
            keep = [i for i in current if i != k]
            trials.append((_lstsq(B[:, keep], Y)[1], k))
        rss, k = min(trials)
        current.remove(k)
        g = _gcv(rss, n, len(current), penalty)
        if g < best_gcv:
            best, best_gcv = list(current), g
    chosen = [terms[i] for i in best]
    coef, _ = _lstsq(B[:, best], Y)
    return chosen, coef


def fit_mars(Z: np.ndarray, Y: np.ndarray, cfg: SpiceConfig) -> tuple[list, np.ndarray]:
    """The terms and coefficients (terms x outputs) of a degree-1 MARS fit of standardised data."""
    terms = _forward(Z, Y, cfg.max_terms, cfg.min_span, cfg.threshold)
    return _backward(Z, Y, terms, cfg.penalty)


def _scale(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean, std = x.mean(0), x.std(0)
    return mean, np.where(std > 1e-12, std, 1.0)


class MarsModel:
    """A fitted degree-1 MARS model of the next state, with its error bound (see the module docstring).

    Quacks like :class:`velm.model.SymbolicModel` where a model environment needs it (names, ``predict``)."""

    def __init__(self, state_names: Sequence[str], action_names: Sequence[str], x_mean, x_std, y_mean, y_std,
                 terms: Sequence[tuple[int, int, float]], coef, bound, meta: dict | None = None):
        self.state_names, self.action_names = tuple(state_names), tuple(action_names)
        self.x_mean, self.x_std = np.asarray(x_mean, float), np.asarray(x_std, float)
        self.y_mean, self.y_std = np.asarray(y_mean, float), np.asarray(y_std, float)
        self.terms = [(int(k), int(j), float(c)) for k, j, c in terms]
        self.coef = np.asarray(coef, float).reshape(len(self.terms), self.n_state)
        self.bound = np.asarray(bound, float)
        self.meta = dict(meta or {})

    @property
    def n_state(self) -> int:
        return len(self.state_names)

    @property
    def n_action(self) -> int:
        return len(self.action_names)

    @property
    def eps(self) -> np.ndarray:
        """The noise of model episodes: none (they step the mean prediction, as the reference's do)."""
        return np.zeros(self.n_state)

    @classmethod
    def fit(cls, states, actions, next_states, state_names: Sequence[str], action_names: Sequence[str],
            cfg: SpiceConfig, seed: int) -> "MarsModel":
        """Fit on the transitions (a seeded ``holdout_fraction`` kept out) and bound the error."""
        from scipy.stats import chi2

        X = np.hstack([np.asarray(states, float), np.asarray(actions, float)])
        Y = np.asarray(next_states, float)
        if len(X) < 2 or not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
            raise ModelError(f"SPICE's model needs at least 2 finite transitions, got {len(X)}")
        order = np.random.default_rng(seed).permutation(len(X))
        n_hold = int(cfg.holdout_fraction * len(X))
        fit_rows = np.sort(order[n_hold:])
        x_mean, x_std = _scale(X[fit_rows])
        y_mean, y_std = _scale(Y[fit_rows])
        Z, U = (X - x_mean) / x_std, (Y - y_mean) / y_std
        terms, coef = fit_mars(Z[fit_rows], U[fit_rows], cfg)
        resid = np.abs(_basis(Z, terms) @ coef - U)
        n = Y.shape[1]
        slack = cfg.bound_slack * np.sqrt(chi2.ppf(cfg.bound_quantile, n))
        bound = (resid.max(0) + slack) * y_std
        hold = np.sort(order[:n_hold])
        meta = {"fitted": int(len(fit_rows)), "held_out": int(n_hold),
                "max_residual_fit": (resid[fit_rows].max(0) * y_std).tolist(),
                "max_residual_held_out": (resid[hold].max(0) * y_std).tolist() if n_hold else None}
        return cls(state_names, action_names, x_mean, x_std, y_mean, y_std, terms, coef, bound, meta)

    # ------------------------------------------------------------------ evaluation
    def predict(self, S, A) -> np.ndarray:
        """The next states of states ``S`` (..., n) under actions ``A`` (..., m)."""
        S, A = np.asarray(S, float), np.asarray(A, float)
        lead = np.broadcast_shapes(S.shape[:-1], A.shape[:-1])
        X = np.concatenate([np.broadcast_to(S, lead + S.shape[-1:]), np.broadcast_to(A, lead + A.shape[-1:])], -1)
        return self.y_mean + self.y_std * (_basis((X - self.x_mean) / self.x_std, self.terms) @ self.coef)

    def local_linear(self, s, a, a_low, a_high) -> LocalLinear:
        """SPICE's linear model at state ``s`` around action ``a``, valid for every action in [a_low, a_high]."""
        s, a = np.asarray(s, float), np.asarray(a, float)
        n = self.n_state
        x0 = np.concatenate([s, a])
        z0 = (x0 - self.x_mean) / self.x_std
        D = np.zeros((len(self.terms), len(x0)))      # d basis / d z at z0
        for k, (kind, j, knot) in enumerate(self.terms):
            if kind == LINEAR:
                D[k, j] = 1.0
            elif kind == HINGE_UP:
                D[k, j] = 1.0 if z0[j] > knot else 0.0
            elif kind == HINGE_DOWN:
                D[k, j] = -1.0 if z0[j] < knot else 0.0
        eps_std = np.zeros(n)
        lo = (np.asarray(a_low, float) - self.x_mean[n:]) / self.x_std[n:]
        hi = (np.asarray(a_high, float) - self.x_mean[n:]) / self.x_std[n:]
        for j in range(n, len(x0)):     # each action's hinges: how far they bend away from the tangent plane
            ks = [k for k, (kind, jj, _) in enumerate(self.terms) if jj == j and kind in (HINGE_UP, HINGE_DOWN)]
            if not ks:
                continue
            knots = [self.terms[k][2] for k in ks]
            pts = np.array([lo[j - n], hi[j - n], *[c for c in knots if lo[j - n] < c < hi[j - n]]])
            Zp = np.repeat(z0[None, :], len(pts), 0)
            Zp[:, j] = pts
            sub = [self.terms[k] for k in ks]
            bend = (_basis(Zp, sub) - _basis(z0, sub) - np.outer(pts - z0[j], D[ks, j])) @ self.coef[ks]
            eps_std += np.max(np.abs(bend), axis=0)    # piecewise linear in the action: extremes at the kinks
        J = (self.y_std[:, None] * (self.coef.T @ D)) / self.x_std[None, :]
        y0 = self.y_mean + self.y_std * (_basis(z0, self.terms) @ self.coef)
        c = y0 - J @ x0
        return LocalLinear(J[:, :n], J[:, n:], c, self.bound + self.y_std * eps_std)

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        return {"kind": "spice_mars", "state_names": list(self.state_names), "action_names": list(self.action_names),
                "x_mean": self.x_mean.tolist(), "x_std": self.x_std.tolist(), "y_mean": self.y_mean.tolist(),
                "y_std": self.y_std.tolist(), "terms": [list(t) for t in self.terms], "coef": self.coef.tolist(),
                "bound": self.bound.tolist(), "meta": self.meta}

    @classmethod
    def from_dict(cls, d: dict) -> "MarsModel":
        if d.get("kind") != "spice_mars":
            raise ModelError("not a SPICE MARS model (kind != 'spice_mars')")
        return cls(d["state_names"], d["action_names"], d["x_mean"], d["x_std"], d["y_mean"], d["y_std"],
                   [tuple(t) for t in d["terms"]], d["coef"], d["bound"], d.get("meta"))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json(cls, text: str) -> "MarsModel":
        return cls.from_dict(json.loads(text))

    def pretty(self) -> list[str]:
        """One line per state dimension: the fitted sum of terms (standardised units)."""
        names = [*self.state_names, *self.action_names]
        out = []
        for i, name in enumerate(self.state_names):
            parts = []
            for (kind, j, knot), b in zip(self.terms, self.coef[:, i]):
                term = {CONST: "1", LINEAR: f"z_{names[j] if j >= 0 else ''}",
                        HINGE_UP: f"max(0, z_{names[j]} - {knot:.3g})",
                        HINGE_DOWN: f"max(0, {knot:.3g} - z_{names[j]})"}[kind]
                parts.append(f"{b:+.4g}*{term}")
            out.append(f"{name}' = " + " ".join(parts))
        return out
