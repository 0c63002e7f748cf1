"""Candidate terms for sparse regression, drawn from the paper's grammar (Fig. 1).

A term is a monomial of the state and action variables times at most one per-variable trigonometric
factor of a state variable: ``sin(x)``, ``cos(x)`` and, at trig degree 2, ``sin(x)*cos(x)`` and ``cos(x)**2``
(``sin(x)**2 = 1 - cos(x)**2`` is left out: it would duplicate columns). Every term is known both as a
sympy expression and as a vectorised numpy evaluation.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import sympy

from velm.expr import symbol

__all__ = ["Term", "monomials", "trig_factors", "build_library", "evaluate", "term_expr"]

_TRIG_KINDS = ("sin", "cos", "sincos", "cos2")


@dataclass(frozen=True)
class Term:
    powers: tuple[int, ...]  # exponent of each input (state then action)
    trig: tuple[int, str] | None = None  # (state index, kind) or None

    @property
    def degree(self) -> int:
        return sum(self.powers)


def monomials(n_inputs: int, degree: int) -> list[tuple[int, ...]]:
    """All exponent vectors of total degree 0..degree, lowest degree first (the constant comes first)."""
    out: list[tuple[int, ...]] = []
    for d in range(degree + 1):
        for combo in itertools.combinations_with_replacement(range(n_inputs), d):
            p = [0] * n_inputs
            for j in combo:
                p[j] += 1
            out.append(tuple(p))
    return out


def trig_factors(n_state: int, trig_degree: int, variables: Sequence[int] | None = None) -> list[tuple[int, str]]:
    """The per-variable trig factors of the state variables (all, or the indices in ``variables``)."""
    kinds = _TRIG_KINDS[:2] if trig_degree == 1 else _TRIG_KINDS
    chosen = range(n_state) if variables is None else sorted(variables)
    return [(i, k) for i in chosen for k in kinds]


def build_library(n_state: int, n_action: int, degree: int, trig: str, trig_degree: int,
                  trig_vars: Sequence[int] | None = None) -> list[Term]:
    """The terms of one library rung: ``trig`` is "none", "single" (monomials plus trig factors) or "products"
    (monomials, and monomials times trig factors); ``trig_vars`` limits the trig factors to those state indices."""
    n_in = n_state + n_action
    monos = monomials(n_in, degree)
    terms = [Term(p) for p in monos]
    if trig == "none":
        return terms
    zero = tuple([0] * n_in)
    factors = trig_factors(n_state, trig_degree, trig_vars)
    if trig == "single":
        return terms + [Term(zero, f) for f in factors]
    return terms + [Term(p, f) for f in factors for p in monos]


def _trig_values(x: np.ndarray, kind: str) -> np.ndarray:
    if kind == "sin":
        return np.sin(x)
    if kind == "cos":
        return np.cos(x)
    if kind == "sincos":
        return np.sin(x) * np.cos(x)
    c = np.cos(x)
    return c * c


def evaluate(terms: Sequence[Term], X: np.ndarray) -> np.ndarray:
    """The design matrix: column k is term k evaluated on the rows of X (inputs: states then actions)."""
    N, n_in = X.shape
    max_pow = max((max(t.powers) for t in terms), default=0)
    powers = np.ones((max_pow + 1, N, n_in))
    for e in range(1, max_pow + 1):
        powers[e] = powers[e - 1] * X
    trig_cache: dict[tuple[int, str], np.ndarray] = {}
    out = np.empty((N, len(terms)))
    with np.errstate(all="ignore"):
        for k, t in enumerate(terms):
            col = np.ones(N)
            for j, e in enumerate(t.powers):
                if e:
                    col = col * powers[e][:, j]
            if t.trig is not None:
                if t.trig not in trig_cache:
                    trig_cache[t.trig] = _trig_values(X[:, t.trig[0]], t.trig[1])
                col = col * trig_cache[t.trig]
            out[:, k] = col
    return out


def term_expr(t: Term, names: Sequence[str]) -> sympy.Expr:
    """The sympy expression of a term over ``names`` (state then action names)."""
    e: sympy.Expr = sympy.Integer(1)
    for name, p in zip(names, t.powers):
        if p:
            e = e * symbol(name) ** p
    if t.trig is not None:
        x = symbol(names[t.trig[0]])
        kind = t.trig[1]
        factor = {
            "sin": sympy.sin(x),
            "cos": sympy.cos(x),
            "sincos": sympy.sin(x) * sympy.cos(x),
            "cos2": sympy.cos(x) ** 2,
        }[kind]
        e = e * factor
    return e
