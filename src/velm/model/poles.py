"""Denominators of a learned expression that may vanish on a box of inputs (poles).

A term ``c / g(s, a)`` can be finite on every sampled transition and still have a pole inside the box the
data spans; any reachable set containing that pole has an unbounded enclosure. :func:`vanishing_denominators`
finds every such denominator with sound interval arithmetic (:func:`velm.interval.eval_sympy`), refining the
box on a grid to remove the overestimation of a single enclosure; a denominator is reported unless every
cell of the grid has an enclosure that excludes 0. :func:`drop_singular_terms` removes terms that carry such a
denominator when their contribution on the data is negligible.
"""

from __future__ import annotations

import itertools
from typing import Mapping, Sequence

import numpy as np
import sympy

from velm.errors import ExpressionError
from velm.expr import symbol
from velm.interval import Interval, eval_sympy

__all__ = ["data_box", "denominators", "vanishing_denominators", "drop_singular_terms"]

#: most grid cells evaluated per denominator (all in one vectorised interval evaluation)
MAX_CELLS = 4096
_SPLITS = (1, 4, 16, 64, 256)


def data_box(X: np.ndarray, names: Sequence[str], card: object, n_state: int) -> dict[str, tuple[float, float]]:
    """Per input (states then actions): the card's bound where it is finite (state clip, action box), else
    the range of the data."""
    lo, hi = np.min(X, axis=0).astype(float), np.max(X, axis=0).astype(float)
    n_act = X.shape[1] - n_state
    given_lo = [getattr(card, "state_clip_low", None), getattr(card, "action_low", None)]
    given_hi = [getattr(card, "state_clip_high", None), getattr(card, "action_high", None)]
    for part, (start, size) in enumerate(((0, n_state), (n_state, n_act))):
        for bound, target, pick in ((given_lo[part], lo, np.minimum), (given_hi[part], hi, np.maximum)):
            if bound is None or size == 0:
                continue
            b = np.broadcast_to(np.asarray(bound, dtype=float), (size,))
            seg = target[start:start + size]
            # a finite card bound replaces the data range; the data still widens it if it lies outside
            target[start:start + size] = np.where(np.isfinite(b), pick(b, seg), seg)
    return {n: (float(lo[j]), float(hi[j])) for j, n in enumerate(names)}


def denominators(e: sympy.Expr) -> list[sympy.Expr]:
    """The bases of every negative power in ``e`` (sympy writes ``a / g`` as ``a * g**-1``), once each."""
    out: list[sympy.Expr] = []
    for p in sympy.preorder_traversal(e):
        if isinstance(p, sympy.Pow) and p.exp.is_number and p.exp.is_negative and p.base not in out:
            if p.base.free_symbols or p.base == 0:
                out.append(p.base)
    return out


def _may_vanish(den: sympy.Expr, box: Mapping[str, tuple[float, float]]) -> bool:
    syms = sorted(den.free_symbols, key=lambda s: s.name)
    if not syms:
        return bool(den == 0)
    if any(s.name not in box for s in syms):
        return True
    for k in _SPLITS:
        if k ** len(syms) > MAX_CELLS and k > 1:
            break
        edges = [np.linspace(box[s.name][0], box[s.name][1], k + 1) for s in syms]
        cells = list(itertools.product(range(k), repeat=len(syms)))
        env = {}
        for d, s in enumerate(syms):
            idx = np.array([c[d] for c in cells])
            env[s] = Interval(edges[d][idx], edges[d][idx + 1])
        try:
            enc = eval_sympy(den, env)
        except (ExpressionError, ValueError, ZeroDivisionError, OverflowError):
            return True
        if not np.any(enc.contains_zero() | ~np.isfinite(enc.lo) | ~np.isfinite(enc.hi)):
            return False
    return True


def vanishing_denominators(e: sympy.Expr, box: Mapping[str, tuple[float, float]]) -> list[sympy.Expr]:
    """Denominators of ``e`` whose sound enclosure over ``box`` (name -> (lo, hi)) may contain 0."""
    return [d for d in denominators(e) if _may_vanish(d, box)]


def _values(e: sympy.Expr, syms: Sequence[sympy.Symbol], X: np.ndarray) -> np.ndarray:
    fn = sympy.lambdify(syms, e, modules="numpy")
    with np.errstate(all="ignore"):
        v = fn(*[X[:, j] for j in range(X.shape[1])])
    return np.broadcast_to(np.asarray(v, dtype=float), (X.shape[0],))


def drop_singular_terms(e: sympy.Expr, names: Sequence[str], X: np.ndarray, X_fit: np.ndarray, y_fit: np.ndarray,
                        box: Mapping[str, tuple[float, float]]) -> tuple[sympy.Expr, list[str]] | None:
    """``e`` without its terms that have a vanishing denominator, when they are negligible: each stays, on
    every row of ``X``, below the largest residual of the remaining expression on the fitting rows
    (``X_fit``, targets ``y_fit``), so dropping it at most doubles that error. None when a singular term
    is not negligible or when the rest still has a pole. Columns of X are in the order of ``names``."""
    syms = [symbol(n) for n in names]
    keep, singular = [], []
    expanded = sympy.expand(e)
    if sympy.count_ops(expanded) > 4 * max(1, sympy.count_ops(e)):
        expanded = e
    for t in sympy.Add.make_args(expanded):
        (singular if vanishing_denominators(t, box) else keep).append(t)
    rest = sympy.Add(*keep)
    if vanishing_denominators(rest, box):
        return None
    scale = float(np.max(np.abs(y_fit - _values(rest, syms, X_fit))))
    for t in singular:
        v = _values(t, syms, X)
        if not np.all(np.isfinite(v)) or float(np.max(np.abs(v))) > scale:
            return None
    return rest, [str(t) for t in singular]
