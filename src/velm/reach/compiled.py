"""A model's dynamics and interval Jacobian compiled once for the engine, and models given by their programs.

The engine needs f (a ``linear_head`` TM program) and the symbolic derivatives of f over states and actions
(an interval program, soundness.md §5-§6), compiled from the model's sympy expressions (``sympy.diff``). A
:class:`PrecompiledModel` carries these programs itself, with no expressions: the model in modal coordinates
(``velm.control.coords``) is one, composed from the original's programs by ``velm.reach.compose``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
import sympy

from velm.errors import ReachError
from velm.interval import eval_sympy
from velm.reach.program import Program, compile_program

__all__ = ["CompiledModel", "PrecompiledModel", "compile_model"]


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


@dataclass(frozen=True)
class PrecompiledModel:
    """A model for the engine given by its compiled programs (``compiled``), its names and its error bound eps
    (n,); it has no expressions, so it cannot be simulated or checked against a formula over its own states."""

    state_names: tuple
    action_names: tuple
    eps: np.ndarray
    compiled: CompiledModel

    @property
    def n_state(self) -> int:
        return len(self.state_names)

    @property
    def n_action(self) -> int:
        return len(self.action_names)

    @cached_property
    def symbols(self) -> tuple:
        from velm.expr import symbol
        return tuple(symbol(nm) for nm in (*self.state_names, *self.action_names))


@lru_cache(maxsize=128)
def _compile_cached(exprs: tuple, symbols: tuple, n: int) -> CompiledModel:
    m = len(symbols) - n
    f = compile_program(list(exprs), list(symbols), linear_head=True)
    entries, jexprs = [], []
    clo = np.zeros((n, n + m))
    chi = np.zeros((n, n + m))
    for i, e in enumerate(exprs):
        for j, s in enumerate(symbols):
            d = sympy.diff(e, s)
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


def compile_model(model: Any) -> CompiledModel:
    """Compile a SymbolicModel's expressions and their Jacobian once (cached on the expressions); a
    :class:`PrecompiledModel` gives its own programs."""
    if isinstance(model, PrecompiledModel):
        if model.compiled.n != model.n_state or model.compiled.m != model.n_action:
            raise ReachError(f"a precompiled model's programs are for {model.compiled.n} states and "
                             f"{model.compiled.m} actions, its names for {model.n_state} and {model.n_action}")
        return model.compiled
    return _compile_cached(tuple(model.exprs), tuple(model.symbols), model.n_state)
