"""The ``sparse`` backend: sequentially thresholded least squares (STLSQ) over a term library.

For each state dimension the increment ``y = s'_i - s_i`` is regressed on the library columns. Library rungs
of growing size are tried (see :class:`velm.model.config.SparseConfig`); each rung yields candidate supports
from STLSQ along a path of thresholds and from forward selection (orthogonal least squares); every candidate
is scored on a validation split of the fitting data, and the sparsest one within ``tolerance`` plus one
standard error of the best validation error wins and is refitted on all fitting data. The rational rung
fits ``y * (1 + psi . d) = theta . c`` (linear in c and d) and predicts ``theta.c / (1 + psi.d)``.
Everything is deterministic given the seed of the validation split.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from threadpoolctl import threadpool_limits
import scipy.linalg
import sympy

from velm.errors import ModelError
from velm.model.config import SparseConfig
from velm.model.data import split
from velm.model.library import Term, build_library, evaluate, term_expr, trig_factors

__all__ = ["SparseFit", "fit_sparse"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SparseFit:
    """The fitted increment of one state dimension."""

    increment: sympy.Expr
    rung: str
    selection: str  # "stlsq@<threshold>" or "forward@<number of terms>"
    n_terms: int
    val_rmse: float


@dataclass
class _Rung:
    name: str
    terms: list[Term]
    psi: list[Term]  # denominator terms (empty: not rational)


def _base_rungs(n_state: int, n_action: int, cfg: SparseConfig) -> list[_Rung]:
    rungs = [_Rung("poly", build_library(n_state, n_action, cfg.degree, "none", cfg.trig_degree), [])]
    if cfg.trig in ("single", "products"):
        rungs.append(_Rung("trig", build_library(n_state, n_action, cfg.degree, "single", cfg.trig_degree), []))
    return rungs


def _rich_rungs(n_state: int, n_action: int, cfg: SparseConfig, trig_vars: Sequence[int] | None) -> list[_Rung]:
    """The products and rational rungs, with trig factors of ``trig_vars`` only (None: all state variables)."""
    if cfg.trig == "none" or (trig_vars is not None and not trig_vars):
        return []
    kind = "products" if cfg.trig == "products" else "single"
    terms = build_library(n_state, n_action, cfg.degree, kind, cfg.trig_degree, trig_vars)
    rungs = [_Rung("products", terms, [])] if cfg.trig == "products" else []
    if cfg.rational:
        zero = tuple([0] * (n_state + n_action))
        psi = [Term(zero, f) for f in trig_factors(n_state, cfg.trig_degree, trig_vars)]
        rungs.append(_Rung("rational", terms, psi))
    return rungs


def _lstsq(A: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    if A.shape[1] == 0:
        return np.zeros(0)
    if ridge > 0:
        n = A.shape[0]
        A = np.vstack([A, np.sqrt(ridge * n) * np.eye(A.shape[1])])
        y = np.concatenate([y, np.zeros(A.shape[1])])
    return scipy.linalg.lstsq(A, y, lapack_driver="gelsy", check_finite=False)[0]


def _ols_screen(A: np.ndarray, y: np.ndarray, k: int) -> np.ndarray:
    """Forward selection by orthogonal least squares: indices of up to k columns of A that explain y.

    At each step the column whose part orthogonal to the chosen ones reduces the residual most is taken
    (more robust than plain matching pursuit when library columns are nearly collinear)."""
    N, p = A.shape
    P = A.copy()  # columns made orthogonal to the chosen ones
    norms0 = np.linalg.norm(A, axis=0)
    chosen: list[int] = []
    usable = norms0 > 0
    r = y.copy()
    ynorm = np.linalg.norm(y)
    while len(chosen) < min(k, N) and usable.any():
        norms = np.linalg.norm(P, axis=0)
        usable &= norms > 1e-8 * norms0  # a column already in the span is useless
        if not usable.any():
            break
        with np.errstate(all="ignore"):
            gain = np.where(usable, np.abs(P.T @ r) / np.where(norms > 0, norms, 1.0), -1.0)
        j = int(np.argmax(gain))
        q = P[:, j] / norms[j]
        usable[j] = False
        chosen.append(j)
        r -= q * (q @ r)
        P -= np.outer(q, q @ P)
        if np.linalg.norm(r) <= 1e-13 * ynorm:
            break
    return np.array(chosen, dtype=int)  # in the order of selection


def _stlsq(A: np.ndarray, y: np.ndarray, active: np.ndarray, thr: float, cfg: SparseConfig) -> tuple[np.ndarray, np.ndarray]:
    """STLSQ from the column set ``active`` at threshold ``thr`` (relative to rms(y)); returns (active, coef)."""
    scale = np.sqrt(np.mean(y * y))
    coef = _lstsq(A[:, active], y, cfg.ridge)
    for _ in range(cfg.max_iter):
        keep = np.abs(coef) >= thr * scale
        if keep.all():
            break
        active = active[keep]
        coef = _lstsq(A[:, active], y, cfg.ridge)
    return active, coef


class _Design:
    """Library columns of one rung on one row set, normalised with the training-row RMS."""

    def __init__(self, rung: _Rung, X: np.ndarray, scale: np.ndarray | None = None, scale_psi: np.ndarray | None = None):
        self.theta = evaluate(rung.terms, X)
        self.psi = evaluate(rung.psi, X) if rung.psi else np.zeros((X.shape[0], 0))
        if scale is None:
            scale = np.sqrt(np.mean(self.theta**2, axis=0))
        self.scale = scale
        self.scale_psi = scale_psi
        with np.errstate(all="ignore"):
            self.theta_n = self.theta / np.where(scale > 0, scale, 1.0)

    def full(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Columns [theta, -y*psi] (normalised) and the scale of the psi part."""
        if self.psi.shape[1] == 0:
            return self.theta_n, np.zeros(0)
        extra = -y[:, None] * self.psi
        s = self.scale_psi if self.scale_psi is not None else np.sqrt(np.mean(extra**2, axis=0))
        with np.errstate(all="ignore"):
            extra_n = extra / np.where(s > 0, s, 1.0)
        return np.hstack([self.theta_n, extra_n]), s


def _predict(design: _Design, active: np.ndarray, coef: np.ndarray, psi_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(prediction, denominator) of a candidate on the rows of ``design``."""
    p = design.theta.shape[1]
    num_idx = active[active < p]
    den_idx = active[active >= p] - p
    c = coef[active < p]
    d = coef[active >= p]
    with np.errstate(all="ignore"):
        num = design.theta_n[:, num_idx] @ c if num_idx.size else np.zeros(design.theta.shape[0])
        den = np.ones(design.theta.shape[0])
        if den_idx.size:
            s = np.where(psi_scale[den_idx] > 0, psi_scale[den_idx], 1.0)
            den = den + design.psi[:, den_idx] @ (d / s)
        return num / den, den


def _usable_columns(A: np.ndarray) -> np.ndarray:
    rms = np.sqrt(np.mean(A * A, axis=0))
    return np.flatnonzero(np.isfinite(rms) & (rms > 0))


def _candidates(rung: _Rung, d_tr: "_Design", d_va: "_Design", y_tr: np.ndarray, y_va: np.ndarray,
                cfg: SparseConfig, thresholds: Sequence[float]) -> list[tuple[float, int, str, np.ndarray]]:
    """Candidate supports of one rung (STLSQ along the threshold path, and the forward-selection path):
    (validation rmse, terms, label, support) per distinct support."""
    A_tr, s_psi = d_tr.full(y_tr)
    active = _usable_columns(A_tr)
    limit = int(cfg.max_columns_ratio * len(y_tr))
    usable = active
    if active.size > limit:
        active = np.sort(active[_ols_screen(A_tr[:, active], y_tr, limit)])
    supports = []
    for thr in thresholds:
        active, coef = _stlsq(A_tr, y_tr, active, thr, cfg)
        supports.append((f"stlsq@{thr:g}", active, coef))
    # and the forward-selection path: nested supports of 1, 2, ... columns (robust to noise on collinear
    # libraries, where thresholding the full least-squares solution keeps the wrong terms)
    order = usable[_ols_screen(A_tr[:, usable], y_tr, min(limit, cfg.max_forward))]
    for k in range(1, order.size + 1):
        sup = np.sort(order[:k])
        supports.append((f"forward@{k}", sup, _lstsq(A_tr[:, sup], y_tr, cfg.ridge)))
    seen = set()
    out = []
    for label, active, coef in supports:
        key = tuple(active.tolist())
        if key in seen:
            continue
        seen.add(key)
        pred, den = _predict(d_va, active, coef, s_psi)
        _, den_tr = _predict(d_tr, active, coef, s_psi)
        if np.min(np.abs(np.concatenate([den, den_tr]))) < cfg.min_denominator:
            continue
        err = float(np.sqrt(np.mean((pred - y_va) ** 2)))
        if np.isfinite(err):
            out.append((err, int(active.size), label, active.copy()))
    return out


def _choose(cands: Sequence[tuple], scale_y: float, tolerance: float, n_val: int):
    """The sparsest candidate whose validation RMSE (first field) is within ``tolerance`` plus one standard
    error (``1/sqrt(2 n_val)`` relative: the "one-standard-error rule") of the best."""
    best = min(c[0] for c in cands)
    allowed = best * (1.0 + tolerance + 1.0 / np.sqrt(2.0 * max(n_val, 1))) + 1e-11 * scale_y
    return min((c for c in cands if c[0] <= allowed), key=lambda c: (c[1], c[0]))


def fit_sparse(
    X: np.ndarray,
    Y: np.ndarray,
    names: Sequence[str],
    n_state: int,
    cfg: SparseConfig,
    rng: np.random.Generator,
    dims: Sequence[int] | None = None,
) -> dict[int, SparseFit]:
    """Fit the increments ``Y[:, i]`` (for i in ``dims``, default all) on inputs ``X`` (states then actions).

    Dimensions that the small rungs fit to rounding level stop there. For the others the products and
    rational rungs are built for each state variable alone (trig factors of that variable only; with
    ``screen_trig_vars``) and for all of them together.

    BLAS runs single-threaded here: the least-squares problems are small, and on a busy machine a threaded
    BLAS made the cart-pole fit 7x slower (1.3 s against 9.9 s on 2 shared cores)."""
    with threadpool_limits(limits=1):
        return _fit_sparse(X, Y, names, n_state, cfg, rng, dims)


def _fit_sparse(X, Y, names, n_state, cfg, rng, dims):
    n_action = X.shape[1] - n_state
    dims = list(range(Y.shape[1])) if dims is None else list(dims)
    tr, va = split(X.shape[0], 1.0 - cfg.val_fraction, rng)
    thresholds = sorted(set(cfg.thresholds))
    scale = {i: float(np.sqrt(np.mean(Y[:, i] ** 2))) for i in dims}
    live = [i for i in dims if scale[i] > 0.0]
    cands: dict[int, list] = {i: [] for i in live}  # (val rmse, terms, rung, threshold, support)

    def run(rungs: list[_Rung], which: list[int]) -> None:
        for rung in rungs:
            if not which:
                return
            d_tr = _Design(rung, X[tr])
            d_va = _Design(rung, X[va], scale=d_tr.scale)
            for i in which:
                for err, nt, label, act in _candidates(rung, d_tr, d_va, Y[tr, i], Y[va, i], cfg, thresholds):
                    cands[i].append((err, nt, rung, label, act, d_tr))

    base = _base_rungs(n_state, n_action, cfg)
    run(base, live)
    # a dimension the small rungs already fit to rounding level needs no richer library
    rest = [i for i in live if not cands[i] or min(c[0] for c in cands[i]) > 1e-11 * scale[i]]
    if cfg.screen_trig_vars and n_state > 1:
        # one trig variable at a time, for every state variable: small libraries that resolve one angle
        # (pendulum, cart-pole) from a few hundred transitions
        for v in range(n_state):
            run(_rich_rungs(n_state, n_action, cfg, [v]), rest)
    # all trig variables together (screened by forward selection when the library is too big)
    run(_rich_rungs(n_state, n_action, cfg, None), rest)

    fits: dict[int, SparseFit] = {}
    for i in dims:
        if scale[i] == 0.0:
            fits[i] = SparseFit(sympy.Integer(0), "poly", "zero", 0, 0.0)
            continue
        if not cands[i]:
            raise ModelError(f"sparse regression found no usable fit for state dimension {i}")
        err, nt, rung, label, active, d_tr = _choose(cands[i], scale[i], cfg.tolerance, len(va))
        fits[i] = SparseFit(_refit(rung, X, Y[:, i], active, names, cfg, d_tr, Y[tr, i]), rung.name, label, nt, err)
        log.debug("dim %d: rung %s, %s, %d terms, validation rmse %.3g", i, rung.name, label, nt, err)
    return fits


def _refit(rung: _Rung, X: np.ndarray, y: np.ndarray, active: np.ndarray, names: Sequence[str], cfg: SparseConfig,
           d_stage: _Design, y_stage: np.ndarray) -> sympy.Expr:
    """Least squares on the chosen support with all fitting rows; returns the increment as sympy."""
    p = len(rung.terms)
    d_all = _Design(rung, X)
    A, s_psi = d_all.full(y)
    coef = _lstsq(A[:, active], y, cfg.ridge)
    _, den = _predict(d_all, active, coef, s_psi)
    if not np.all(np.isfinite(coef)) or np.min(np.abs(den)) < cfg.min_denominator:
        # keep the stage fit (it passed the denominator check) rather than a refit that did not
        A, s_psi = d_stage.full(y_stage)
        coef = _lstsq(A[:, active], y_stage, cfg.ridge)
        d_all = d_stage
    num = sympy.Integer(0)
    den_e = sympy.Integer(1)
    for j, c in zip(active, coef):
        if j < p:
            s = d_all.scale[j]
            num += sympy.Float(float(c / s)) * term_expr(rung.terms[j], names)
        else:
            k = j - p
            den_e += sympy.Float(float(c / s_psi[k])) * term_expr(rung.psi[k], names)
    return num / den_e if den_e != 1 else num
