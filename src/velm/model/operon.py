"""The ``operon`` backend: pyoperon's genetic-programming ``SymbolicRegressor`` behind a small adapter.

One regressor per state dimension fits the increment ``s'_i - s_i`` over the inputs (states then actions)
with the paper's grammar. Its infix output (e.g. ``((-0.5) + (1.0 * sin((2.0 * X1))))``) is printed with
placeholder variable names, parsed by :func:`velm.expr.parse_arith` (never evaluated), and then simplified:
expanded into a sum, inner constants rounded to the precision operon computes in (float32), and the outer
coefficients of the sum refitted by float64 least squares. The simplified form is kept only when it fits
the training data as well as the raw one.

A fit ends at ``generations`` or after its share of ``evaluation_budget`` (see :func:`evaluations_per_dim`),
whichever comes first, so the same seed gives the same expression on a busy or an idle machine (see
docs/models.md).
The wall-clock ``time_limit`` is only a safety net: a fit it ends is reported (``stopped_by="time_limit"``
in the stats, and a warning), because its result depends on the machine's speed and load.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from typing import Sequence

import numpy as np
import sympy

from velm.errors import ExpressionError, ModelError
from velm.expr import parse_arith, symbol
from velm.model.config import OperonConfig

__all__ = ["fit_operon_dim", "operon_to_sympy", "simplify_increment", "evaluations_per_dim", "stop_reason"]

log = logging.getLogger(__name__)


def _placeholders(n: int) -> list[str]:
    return [f"_v{j}" for j in range(n)]


def operon_to_sympy(text: str, names: Sequence[str]) -> sympy.Expr:
    """Parse operon's infix string (written with :func:`_placeholders` names) into sympy over ``names``."""
    ph = _placeholders(len(names))
    try:
        e = parse_arith(text, ph)
    except ExpressionError as exc:
        # 'nan' / 'inf' constants or an operator outside the grammar: a bad fit, not a crash
        raise ModelError(f"operon produced an expression velm cannot read: {exc}") from exc
    return e.xreplace({symbol(p): symbol(n) for p, n in zip(ph, names)})


def _to_floats(e: sympy.Expr) -> sympy.Expr:
    reps = {r: sympy.Float(float(r)) for r in e.atoms(sympy.Rational) if not r.is_Integer}
    return e.xreplace(reps) if reps else e


def _round_floats(e: sympy.Expr, digits: int) -> sympy.Expr:
    reps = {}
    for f in e.atoms(sympy.Float):
        v = float(f"{float(f):.{digits}g}")
        reps[f] = sympy.Integer(int(v)) if v.is_integer() and abs(v) < 2**53 else sympy.Float(v)
    return e.xreplace(reps) if reps else e


def _values(e: sympy.Expr, syms: Sequence[sympy.Symbol], X: np.ndarray) -> np.ndarray:
    fn = sympy.lambdify(syms, e, modules="numpy")
    with np.errstate(all="ignore"):
        v = fn(*[X[:, j] for j in range(X.shape[1])])
    return np.broadcast_to(np.asarray(v, dtype=float), (X.shape[0],)).copy()


def simplify_increment(e: sympy.Expr, syms: Sequence[sympy.Symbol], X: np.ndarray, y: np.ndarray, digits: int) -> sympy.Expr:
    """A compact form of ``e`` that fits (X, y) at least about as well (see the module docstring)."""
    raw = _to_floats(e)
    raw_v = _values(raw, syms, X)
    raw_mse = float(np.mean((raw_v - y) ** 2)) if np.all(np.isfinite(raw_v)) else math.inf
    try:
        expanded = sympy.expand(raw)
        if sympy.count_ops(expanded) > 4 * max(1, sympy.count_ops(raw)):
            expanded = raw
        expanded = _round_floats(expanded, digits)
        terms = sympy.Add.make_args(expanded)
        bases = []
        for t in terms:
            c, b = t.as_coeff_Mul()
            bases.append(b)
        # refit the outer coefficients in float64 (the constant term has base 1)
        cols = np.column_stack([_values(b, syms, X) for b in bases])
        if not np.all(np.isfinite(cols)):
            return raw
        coef = np.linalg.lstsq(cols, y, rcond=None)[0]
        # drop terms whose contribution on the data is negligible, then refit the rest
        contrib = np.abs(coef) * np.max(np.abs(cols), axis=0)
        keep = contrib > 1e-9 * (np.max(np.abs(y)) + 1e-300)
        if 0 < keep.sum() < keep.size:
            bases = [b for b, k in zip(bases, keep) if k]
            cols = cols[:, keep]
            coef = np.linalg.lstsq(cols, y, rcond=None)[0]
        polished = sympy.Add(*[sympy.Float(float(c)) * b for c, b in zip(coef, bases) if c != 0.0])
        pol_v = _values(polished, syms, X)
        pol_mse = float(np.mean((pol_v - y) ** 2)) if np.all(np.isfinite(pol_v)) else math.inf
    except (TypeError, ValueError, ZeroDivisionError, np.linalg.LinAlgError) as exc:  # sympy/numpy refusals
        log.debug("simplification failed (%s); keeping the raw operon expression", exc)
        return raw
    scale = float(np.mean(y * y)) + 1e-300
    if pol_mse <= raw_mse * 1.01 + 1e-24 * scale:
        return polished
    return raw


#: a fitness evaluation costs about as much as this many rows more than it has (operon's fixed cost per
#: evaluation, measured: 18 us on 200 rows, 75 us on 5000); it makes the budget a measure of time
ROW_OVERHEAD = 1000


def evaluations_per_dim(cfg: OperonConfig, n_rows: int, n_dims: int) -> int:
    """pyoperon's ``max_evaluations`` for one of ``n_dims`` fits on ``n_rows`` rows: an even share of
    ``cfg.evaluation_budget`` (counted in evaluations x (rows + ROW_OVERHEAD)). The default 2.4e9 gives
    pyoperon's own default, 1e6 evaluations per dimension, to the pendulum's 2 x 200 rows."""
    return max(1, int(cfg.evaluation_budget / ((max(0, n_rows) + ROW_OVERHEAD) * max(1, n_dims))))


def fit_operon_dim(
    X: np.ndarray, y: np.ndarray, names: Sequence[str], cfg: OperonConfig, seed: int, time_limit: float,
    max_evaluations: int | None = None,
) -> tuple[sympy.Expr, dict]:
    """One regressor fit of the increment ``y``; returns (simplified sympy increment, stats).

    ``max_evaluations`` defaults to the whole ``evaluation_budget`` over the rows of ``X`` (one dimension);
    ``time_limit`` (seconds) is the safety net."""
    if max_evaluations is None:
        max_evaluations = evaluations_per_dim(cfg, X.shape[0], 1)
    try:
        from pyoperon.sklearn import SymbolicRegressor
    except ImportError as exc:  # pragma: no cover - pyoperon is a dependency
        raise ModelError("the operon backend needs pyoperon (pip install 'pyoperon>=0.6,<0.7')") from exc
    reg = SymbolicRegressor(
        allowed_symbols=cfg.symbols,
        population_size=cfg.population_size,
        generations=cfg.generations,
        max_length=cfg.max_length,
        max_depth=cfg.max_depth,
        optimizer_iterations=cfg.local_iterations,
        objectives=[cfg.objective],
        n_threads=cfg.n_threads,
        max_evaluations=int(max_evaluations),
        max_time=max(1, int(math.ceil(time_limit))),
        random_state=int(seed) % (2**63),
        initialization_method="btc",
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reg.fit(X, y)
    seconds = time.perf_counter() - t0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        text = reg.get_model_string(reg.model_, precision=20, names=_placeholders(X.shape[1]))
    e = operon_to_sympy(text, names)
    syms = [symbol(n) for n in names]
    simple = simplify_increment(e, syms, X, y, cfg.sig_digits)
    st = reg.stats_
    generations = int(st.get("generations", 0))
    evaluations = int(st.get("residual_evaluations", 0)) + int(st.get("jacobian_evaluations", 0))
    stopped_by = stop_reason(generations, evaluations, seconds, cfg, max(1, int(math.ceil(time_limit))), max_evaluations)
    if stopped_by == "time_limit":
        log.warning(
            "operon stopped by its wall-clock safety net (%.0f s) after %d of %d generations and %d of %d "
            "evaluations: this fit depends on the machine's load; raise operon.time_limit or lower the budget",
            seconds, generations, cfg.generations, evaluations, max_evaluations,
        )
    stats = {
        "generations": generations,
        "evaluations": evaluations,
        "max_evaluations": int(max_evaluations),
        "stopped_by": stopped_by,
        "fit_seconds": round(seconds, 3),
        "length": int(st.get("model_length", 0)),
    }
    return simple, stats


def stop_reason(generations: int, evaluations: int, seconds: float, cfg: OperonConfig, max_time: int,
                max_evaluations: int) -> str:
    """What ended a fit: "evaluations", "generations", "time_limit", or "other" (none of the three)."""
    if evaluations >= max_evaluations:
        return "evaluations"
    if generations >= cfg.generations:
        return "generations"
    if seconds >= 0.95 * max_time:
        return "time_limit"
    return "other"
