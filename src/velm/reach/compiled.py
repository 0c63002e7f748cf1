"""A model's dynamics and interval Jacobian compiled once for the engine, and the exact-Jacobian channel.

The engine needs f (a ``linear_head`` TM program) and the symbolic derivatives of f over states and actions
(an interval program, soundness.md §5-§6). By default sympy differentiates the expressions; a caller that
knows the exact derivatives in a cheaper form passes them as an :class:`ExactJacobian` (the modal coordinates
of ``velm.control.coords`` do: the chain rule through the rational change of coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import sympy

from velm.errors import ReachError
from velm.interval import eval_sympy
from velm.reach.program import Program, compile_program

__all__ = ["ExactJacobian", "CompiledModel", "compile_model"]


@dataclass(frozen=True)
class ExactJacobian:
    """The exact derivatives ``rows[i][j] = d exprs[i] / d symbols[j]`` (sympy) of a model's expressions over its
    states and actions, tied to those very expression and symbol objects: :func:`compile_model` accepts it only
    for a model whose ``exprs`` and ``symbols`` are them (identity, not equality)."""

    exprs: tuple
    symbols: tuple
    rows: tuple

    def matches(self, model: Any) -> bool:
        exprs, syms = tuple(model.exprs), tuple(model.symbols)
        return (len(self.exprs) == len(exprs) and len(self.symbols) == len(syms)
                and all(a is b for a, b in zip(self.exprs, exprs)) and all(a is b for a, b in zip(self.symbols, syms))
                and len(self.rows) == len(exprs) and all(len(r) == len(syms) for r in self.rows))


@dataclass
class CompiledModel:
    """f as a ``linear_head`` program; its non-constant derivatives as one interval program ``jac`` whose
    output k is the entry (``jac_rows[k]``, ``jac_cols[k]``) over states and actions; the constant entries
    enclosed in ``const_jac_lo/hi`` (n, n + m), 0 elsewhere."""

    n: int
    m: int
    f: Program
    jac: Program | None
    jac_rows: np.ndarray
    jac_cols: np.ndarray
    const_jac_lo: np.ndarray
    const_jac_hi: np.ndarray
    #: whether the derivative program has sin/cos/exp/division (costly to evaluate: the engine reuses it longer)
    costly_jacobian: bool = field(default=False)

    @property
    def jac_entries(self) -> list[tuple[int, int]]:
        return list(zip(self.jac_rows.tolist(), self.jac_cols.tolist()))


@lru_cache(maxsize=128)
def _compile_cached(exprs: tuple, symbols: tuple, n: int, rows: tuple | None) -> CompiledModel:
    m = len(symbols) - n
    f = compile_program(list(exprs), list(symbols), linear_head=True)
    entries, jexprs = [], []
    clo = np.zeros((n, n + m))
    chi = np.zeros((n, n + m))
    for i, e in enumerate(exprs):
        for j, s in enumerate(symbols):
            d = sympy.diff(e, s) if rows is None else rows[i][j]
            if d == 0:
                continue
            if not d.free_symbols:
                iv = eval_sympy(d, {})
                clo[i, j], chi[i, j] = float(iv.lo), float(iv.hi)
            else:
                entries.append((i, j))
                jexprs.append(d)
    jac = compile_program(jexprs, list(symbols)) if jexprs else None
    costly = jac is not None and any(op.code in ("sin", "cos", "exp", "recip") for op in jac.ops)
    return CompiledModel(n, m, f, jac, np.array([i for i, _ in entries], dtype=np.int64),
                         np.array([j for _, j in entries], dtype=np.int64), clo, chi, costly)


def compile_model(model: Any, jacobian: ExactJacobian | None = None) -> CompiledModel:
    """Compile a SymbolicModel's expressions and their Jacobian once (cached on the expressions).

    ``jacobian`` gives the exact derivatives instead of ``sympy.diff``; it must belong to this model's very
    expressions and symbols (:meth:`ExactJacobian.matches`), else ``ReachError``."""
    syms = tuple(model.symbols)
    exprs = tuple(model.exprs)
    rows = None
    if jacobian is not None:
        if not isinstance(jacobian, ExactJacobian):
            raise ReachError(f"jacobian must be a velm.reach.ExactJacobian, got {type(jacobian).__name__}")
        if not jacobian.matches(model):
            raise ReachError("jacobian was built for other expressions or symbols than this model's (pass the "
                             "ExactJacobian of this very model, or none)")
        rows = jacobian.rows
    return _compile_cached(exprs, syms, model.n_state, rows)
