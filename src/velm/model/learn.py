"""LearnModel (paper Section 3.1): fit f on part of the data, bound its error on the rest.

Both backends fit the *increment* s' - s of each state dimension, not s' itself: the benchmarks are
Euler-discretised (s' = s + dt * g(s, a)), so the increment is the small, smooth part that carries all the
information, while fitting s' directly makes the regressor spend its accuracy on reproducing the identity
(a relative error of 1e-3 on s' would be an error of order 1e-3 / dt on g). The returned expressions are
s'_i = s_i + (fitted increment).

Every fitted expression is checked before it is kept: it must be finite on the data, and none of its
denominators may vanish on the data box (states and actions; the card's state clip and action box where
finite), enclosed with sound interval arithmetic (:mod:`velm.model.poles`). A fit with such a pole first
loses its singular terms when they are negligible on the fitting data, else the dimension is refitted
(next seed, simpler library, other backend); only when every attempt has a pole is one kept, with a
warning and ``meta["dims"][i]["vanishing_denominators"]``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from typing import Any, Mapping

import numpy as np
import sympy

from velm.errors import ExpressionError, ModelError
from velm.expr import expr_to_text, parse_arith, symbol
from velm.model.bound import scenario_bound
from velm.model.config import LearnConfig
from velm.model.data import as_arrays, clean, split
from velm.model.metrics import nrmse
from velm.model.poles import data_box, drop_singular_terms, vanishing_denominators
from velm.model.sparse import fit_sparse
from velm.model.symbolic import SymbolicModel

__all__ = ["learn", "BACKENDS"]

log = logging.getLogger(__name__)

BACKENDS = ("sparse", "operon")


def _config(config: LearnConfig | Mapping[str, Any] | None) -> LearnConfig:
    if config is None:
        return LearnConfig()
    if isinstance(config, LearnConfig):
        return config
    if isinstance(config, Mapping):
        return LearnConfig.from_dict(config)
    raise ModelError(f"config must be a LearnConfig or a mapping, got {type(config).__name__}")


def _canonical(e: sympy.Expr, names: tuple[str, ...]) -> sympy.Expr:
    """The expression exactly as a model file would give it back (exact rational constants)."""
    return parse_arith(expr_to_text(e), names)


def _finite_on(e: sympy.Expr, names: tuple[str, ...], X: np.ndarray) -> bool:
    if e.has(sympy.zoo, sympy.oo, -sympy.oo, sympy.nan):
        return False
    fn = sympy.lambdify([symbol(n) for n in names], e, modules="numpy")
    with np.errstate(all="ignore"):
        v = np.asarray(fn(*[X[:, j] for j in range(X.shape[1])]), dtype=float)
    return bool(np.all(np.isfinite(v)))


#: the resolution of float32 data relative to 1 (the float32 spacing at 1, i.e. its machine epsilon):
#: the relative floor on eps for float32 data (a property of the data, not a rounding allowance of the verifier)
FLOAT32_EPS = float(np.spacing(np.float32(1.0)))


def is_float32_data(*arrays: np.ndarray) -> bool:
    """True when every value is exactly a float32 (the data came from a float32 environment, whatever
    dtype it was stored in since: concatenation into float64 arrays keeps the values)."""
    for a in arrays:
        a = np.asarray(a)
        if a.dtype == np.float32:
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            if not np.array_equal(a.astype(np.float32).astype(a.dtype), a):
                return False
    return True


def eps_floor_relative(data_is_float32: bool, cfg: LearnConfig) -> float:
    """The relative floor on eps: ``cfg.eps_floor``, raised to float32's resolution for float32 data."""
    return max(cfg.eps_floor, FLOAT32_EPS) if data_is_float32 else cfg.eps_floor


def _without_poles(e: sympy.Expr, i: int, names: tuple[str, ...], X_fit: np.ndarray, Y_fit: np.ndarray,
                   X_all: np.ndarray, box: dict) -> tuple[sympy.Expr | None, list[str], list[str]]:
    """(expression without a vanishing denominator or None, dropped terms, the vanishing denominators).

    Singular terms are dropped when each stays, on every data row, below the largest residual of the rest
    on the fitting rows (not the held-out rows: those must not shape f, they bound its error)."""
    poles = vanishing_denominators(e, box)
    if not poles:
        return e, [], []
    out = drop_singular_terms(e, names, X_all, X_fit, X_fit[:, i] + Y_fit[:, i], box)
    if out is None:
        return None, [], [str(d) for d in poles]
    rest, dropped = out
    try:
        rest = _canonical(rest, names)
    except ExpressionError:
        return None, [], [str(d) for d in poles]
    if vanishing_denominators(rest, box) or not _finite_on(rest, names, X_all):
        return None, [], [str(d) for d in poles]
    return rest, dropped, [str(d) for d in poles]


def _attempts(backend: str, cfg: LearnConfig, seed: int) -> list[tuple[str, Any, int]]:
    sparse = [
        ("sparse", cfg.sparse, seed),
        ("sparse", replace(cfg.sparse, rational=False), seed + 1),
        ("sparse", replace(cfg.sparse, rational=False, trig="none"), seed + 2),
    ]
    operon = [("operon", cfg.operon, seed * 1000 + 100 * k) for k in range(cfg.operon.max_refits + 1)]
    if backend == "sparse":
        return sparse + (operon[:1] if cfg.fallback else [])
    return operon + (sparse if cfg.fallback else [])


def _fit_dims(backend: str, X_fit: np.ndarray, Y_fit: np.ndarray, X_all: np.ndarray, names: tuple[str, ...],
              n_state: int, cfg: LearnConfig, seed: int, box: dict | None = None) -> tuple[list[sympy.Expr], list[dict]]:
    """Fit every dimension; refit (new seed, simpler library, other backend) any whose expression is not
    finite on the data or has a denominator that may vanish on ``box`` (name -> (lo, hi); default: the
    range of ``X_all``). Never returns a non-finite expression; returns one with a possibly vanishing
    denominator only when every attempt had one, with a warning and ``vanishing_denominators`` in its info."""
    if box is None:
        box = {n: (float(np.min(X_all[:, j])), float(np.max(X_all[:, j]))) for j, n in enumerate(names)}
    pending = list(range(n_state))
    exprs: dict[int, sympy.Expr] = {}
    info: dict[int, dict] = {i: {"refits": 0} for i in range(n_state)}
    last_resort: dict[int, tuple[sympy.Expr, dict, str, list[str]]] = {}
    for kind, sub, s in _attempts(backend, cfg, seed):
        if not pending:
            break
        if kind == "sparse":
            fits = fit_sparse(X_fit, Y_fit, names, n_state, sub, np.random.default_rng(s), dims=pending)
            found = {i: (f.increment, {"rung": f.rung, "selection": f.selection, "terms": f.n_terms}) for i, f in fits.items()}
        else:
            from velm.model.operon import evaluations_per_dim, fit_operon_dim

            found = {}
            budget = evaluations_per_dim(sub, X_fit.shape[0], n_state)
            for i in pending:
                try:
                    inc, stats = fit_operon_dim(X_fit, Y_fit[:, i], names, sub, s + i, sub.time_limit / n_state,
                                                max_evaluations=budget)
                    found[i] = (inc, stats)
                except ModelError as exc:
                    log.warning("state %s: %s", names[i], exc)
        for i in list(pending):
            if i not in found:
                info[i]["refits"] += 1
                continue
            inc, stats = found[i]
            e = symbol(names[i]) + inc
            if not e.has(sympy.zoo, sympy.oo, -sympy.oo, sympy.nan):
                try:
                    e = _canonical(e, names)
                except ExpressionError as exc:  # e.g. a function outside the expression language
                    log.warning("state %s: unusable %s expression (%s)", names[i], kind, exc)
                    e = sympy.nan
            if not _finite_on(e, names, X_all):
                log.warning("state %s: the %s fit yields NaN/inf on the data; refitting", names[i], kind)
                info[i]["refits"] += 1
                continue
            kept, dropped, poles = _without_poles(e, i, names, X_fit, Y_fit, X_all, box)
            if kept is None:
                log.warning("state %s: the %s fit has denominator(s) %s that may vanish on the data box; refitting",
                            names[i], kind, poles)
                info[i]["refits"] += 1
                info[i].setdefault("rejected_poles", []).append({"backend": kind, "denominators": poles})
                last_resort.setdefault(i, (e, stats, kind, poles))
                continue
            if dropped:
                log.info("state %s: dropped the negligible singular term(s) %s of the %s fit", names[i], dropped, kind)
                info[i]["dropped_singular_terms"] = dropped
                e = kept
            exprs[i] = e
            info[i].update(stats, backend=kind)
            pending.remove(i)
    for i in [j for j in pending if j in last_resort]:
        e, stats, kind, poles = last_resort[i]
        log.warning("state %s: every fit has a denominator that may vanish on the data box (%s); keeping the first "
                    "(%s): reachability over a box containing the pole will report it", names[i], poles, kind)
        exprs[i] = e
        info[i].update(stats, backend=kind, vanishing_denominators=poles)
        pending.remove(i)
    if pending:
        raise ModelError(
            f"could not fit a finite expression for {[names[i] for i in pending]} after "
            f"{len(_attempts(backend, cfg, seed))} attempts; check the data (outliers, huge magnitudes)"
        )
    return [exprs[i] for i in range(n_state)], [info[i] for i in range(n_state)]


def learn(transitions: Any, card: Any, backend: str = "sparse", seed: int = 0,
          config: LearnConfig | Mapping[str, Any] | None = None) -> SymbolicModel:
    """Learn ``F(s, a) = f(s, a) + [-eps, eps]`` from transitions of the benchmark described by ``card``.

    ``transitions``: a velm ``Transitions`` (or anything with ``states``, ``actions``, ``next_states``).
    ``card``: supplies ``state_names``, ``action_names`` and the optional ``state_clip_low/high``.
    The model's ``eps`` bounds the held-out residuals, ``delta`` is the per-step probability delta_M that a
    fresh transition leaves F (all dimensions together), ``confidence`` the confidence of that statement
    (see :mod:`velm.model.bound`); ``meta`` records the split sizes, dropped rows, accuracy and timing.
    """
    t0 = time.perf_counter()
    if backend not in BACKENDS:
        raise ModelError(f"unknown model backend {backend!r}; choose one of {BACKENDS}")
    cfg = _config(config)
    sn = tuple(str(x) for x in card.state_names)
    an = tuple(str(x) for x in card.action_names)
    names = sn + an
    n = len(sn)
    raw = as_arrays(transitions, n, len(an))
    cd = clean(raw, card, cfg.max_bad_fraction)
    data = cd.data
    N = len(data)
    n_fit = int(round(cfg.fit_fraction * N))
    if min(n_fit, N - n_fit) < cfg.min_samples:
        need = math.ceil(cfg.min_samples / min(cfg.fit_fraction, 1 - cfg.fit_fraction))
        raise ModelError(
            f"too few usable transitions: {N} (of {cd.n_input}; {cd.n_nonfinite} non-finite and {cd.n_clipped} "
            f"with a clipped successor left out), need at least {need} for min_samples={cfg.min_samples} in both "
            "the fitting and the held-out part; collect more episodes"
        )
    rng = np.random.default_rng(seed)
    fit_idx, hold_idx = split(N, cfg.fit_fraction, rng)
    X = np.hstack([data.states, data.actions])
    Y = data.next_states - data.states
    box = data_box(X, names, card, n)
    exprs, info = _fit_dims(backend, X[fit_idx], Y[fit_idx], X, names, n, cfg, seed, box)

    model = SymbolicModel(sn, an, exprs, 0.0)
    S_h, A_h, S2_h = data.states[hold_idx], data.actions[hold_idx], data.next_states[hold_idx]
    pred = model.predict(S_h, A_h)
    residual = S2_h - pred
    f32 = is_float32_data(data.states, data.next_states)
    floor_rel = eps_floor_relative(f32, cfg)
    floor = floor_rel * np.maximum(1.0, np.max(np.abs(data.next_states), axis=0))
    bound = scenario_bound(residual, cfg.beta, cfg.inflation, floor)
    score = nrmse(pred, S2_h)
    seconds = time.perf_counter() - t0
    meta = {
        "backend": backend,
        "seed": int(seed),
        "target": "increment",
        "seconds": round(seconds, 4),
        "n_input": cd.n_input,
        "n_dropped_nonfinite": cd.n_nonfinite,
        "n_dropped_clipped": cd.n_clipped,
        "n_fit": int(fit_idx.size),
        "n_holdout": int(hold_idx.size),
        "beta": cfg.beta,
        "inflation": cfg.inflation,
        "delta_per_dim": bound.delta_dim,
        "max_residual": [float(x) for x in bound.max_residual],
        "nrmse_holdout": [float(x) for x in score],
        "float32_data": f32,
        "eps_floor_relative": floor_rel,
        "box": {k: [lo, hi] for k, (lo, hi) in box.items()},
        "time_limit_hit": any(d.get("stopped_by") == "time_limit" for d in info),
        "vanishing_denominators": {sn[i]: d["vanishing_denominators"] for i, d in enumerate(info)
                                   if "vanishing_denominators" in d},
        "dims": info,
    }
    log.info("learned a %s model in %.2fs: eps=%s delta_M=%.3g", backend, seconds, bound.eps, bound.delta)
    return SymbolicModel(sn, an, model.exprs, bound.eps, delta=bound.delta, confidence=bound.confidence, meta=meta)
