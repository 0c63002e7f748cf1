"""The learned (or given) nondeterministic model F(s, a) = f(s, a) + [-eps, eps]."""

from __future__ import annotations

import json
import math
import numbers
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import sympy

from velm.datafile import parse_json_text
from velm.errors import ExpressionError, ModelError
from velm.expr import check_finite, check_names, expr_to_text, numpy_ready, parse_arith, symbol

__all__ = ["SymbolicModel"]

_JSON_FORMAT = "velm.SymbolicModel/1"


_NAME = re.compile(r"[A-Za-z_][A-Za-z_0-9]*\Z")


def _names(v: Any, what: str, allow_empty: bool) -> tuple[str, ...]:
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence) and not isinstance(v, np.ndarray):
        raise ModelError(f"{what} must be a list of names, got {type(v).__name__}")
    out = tuple(v)
    if not out and not allow_empty:
        raise ModelError(f"{what} must not be empty")
    for n in out:
        if not isinstance(n, str) or not _NAME.match(n) or n in {"and", "or", "not"}:
            raise ModelError(f"{what}: {n!r} is not a usable name (letters, digits and '_'; not and/or/not)")
    return out


def _probability(v: Any, what: str) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0 <= v <= 1 or not math.isfinite(v):
        raise ModelError(f"{what} must be None or a number in [0, 1], got {v!r}")
    return float(v)


def _as_expr(e: Any, names: Sequence[str], what: str) -> sympy.Expr:
    if isinstance(e, str):
        expr = parse_arith(e, names)
    elif isinstance(e, numbers.Real) and not isinstance(e, bool):
        if isinstance(e, numbers.Integral):
            expr = sympy.Integer(int(e))
        elif math.isfinite(e):
            expr = sympy.Float(float(e))
        else:
            raise ExpressionError(f"{what}: the constant {e!r} is not finite")
    elif isinstance(e, sympy.Basic):
        # re-symbolise so that plain Symbol('x') and the real symbol velm uses are the same variable
        expr = e.xreplace({s: symbol(str(s)) for s in e.free_symbols})
    else:
        raise ExpressionError(f"{what}: expected a string or a sympy expression, got {type(e).__name__}")
    check_finite(expr, what)
    check_names(expr, names, what)
    return expr


def _eps(v: Any, n: int) -> np.ndarray:
    """eps as n finite non-negative doubles (a number is the same bound for every state)."""
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ModelError(f"eps must be a number or a list of {n} numbers, got {v!r}") from None
    if arr.shape not in ((), (1,), (n,)):
        raise ModelError(f"eps must be a number or a list of {n} numbers (one per state), got shape {arr.shape}")
    eps = np.broadcast_to(arr, (n,)).copy()
    if not np.all(np.isfinite(eps)) or np.any(eps < 0):
        raise ModelError(f"eps must be finite and non-negative per state, got {eps}")
    return eps


@dataclass
class SymbolicModel:
    """Next-state expressions ``s'_i = f_i(s, a)`` with a per-state error bound ``eps``.

    ``delta`` and ``confidence`` state the residual risk: with probability at least ``confidence`` over the
    held-out data, a fresh transition falls outside ``F`` (in any dimension) with probability at most
    ``delta`` -- the per-step delta_M of Theorem 1 (see :mod:`velm.model.bound`). ``meta`` holds anything
    else worth saving (backend, fit time, per-dimension delta).
    """

    state_names: Sequence[str]
    action_names: Sequence[str]
    exprs: Sequence[Any]
    eps: Any = 0.0
    delta: float | None = None
    confidence: float | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.state_names = _names(self.state_names, "state_names", allow_empty=False)
        self.action_names = _names(self.action_names, "action_names", allow_empty=True)
        names = [*self.state_names, *self.action_names]
        if len(set(names)) != len(names):
            raise ModelError(f"state and action names must be distinct, got {names}")
        if isinstance(self.exprs, (str, bytes, sympy.Basic)) or not isinstance(self.exprs, (Sequence, np.ndarray)):
            raise ModelError(f"exprs must be a list of expressions, one per state variable, got {type(self.exprs).__name__}")
        if len(self.exprs) != len(self.state_names):
            raise ModelError(
                f"need one next-state expression per state variable ({len(self.state_names)}), got {len(self.exprs)}"
            )
        self.exprs = tuple(
            _as_expr(e, names, f"expression for {n}'") for e, n in zip(self.exprs, self.state_names)
        )
        self.eps = _eps(self.eps, len(self.state_names))
        self.delta = _probability(self.delta, "delta")
        self.confidence = _probability(self.confidence, "confidence")
        if not isinstance(self.meta, Mapping):
            raise ModelError(f"meta must be a mapping, got {type(self.meta).__name__}")
        self.meta = dict(self.meta)
        self._fn = None
        self._symbols = tuple(symbol(n) for n in names)

    # ------------------------------------------------------------------ evaluation
    @property
    def n_state(self) -> int:
        return len(self.state_names)

    @property
    def n_action(self) -> int:
        return len(self.action_names)

    @property
    def symbols(self) -> tuple[sympy.Symbol, ...]:
        """State symbols then action symbols, in order."""
        return self._symbols

    def _compiled(self):
        if self._fn is None:
            self._fn = [sympy.lambdify(self.symbols, numpy_ready(e), modules="numpy") for e in self.exprs]
        return self._fn

    def predict(self, S: np.ndarray, A: np.ndarray) -> np.ndarray:
        """f(S, A) for a batch: S of shape (..., n), A of shape (..., m); returns (..., n)."""
        S = np.asarray(S, dtype=float)
        A = np.asarray(A, dtype=float)
        if S.shape[-1] != self.n_state or A.shape[-1] != self.n_action:
            raise ModelError(
                f"predict expects states with {self.n_state} and actions with {self.n_action} columns, "
                f"got shapes {S.shape} and {A.shape}"
            )
        batch = np.broadcast_shapes(S.shape[:-1], A.shape[:-1])
        args = [np.broadcast_to(S[..., i], batch) for i in range(self.n_state)]
        args += [np.broadcast_to(A[..., j], batch) for j in range(self.n_action)]
        out = np.empty(batch + (self.n_state,))
        with np.errstate(all="ignore"):
            for i, fn in enumerate(self._compiled()):
                out[..., i] = fn(*args)
        return out

    def contains(self, S: np.ndarray, A: np.ndarray, S_next: np.ndarray) -> np.ndarray:
        """Per transition and dimension: is ``S_next`` inside ``f(S, A) + [-eps, eps]``? Shape (..., n)."""
        residual = np.abs(np.asarray(S_next, dtype=float) - self.predict(S, A))
        return residual <= self.eps

    # ------------------------------------------------------------------ display and files
    def pretty(self) -> str:
        """The equations as a person reads them, one line per state variable."""
        lines = []
        for name, e, eps in zip(self.state_names, self.exprs, self.eps):
            # sympy.N leaves rationals inside function arguments alone (sin(21715109*x/50000000)): round them too
            inner = e.replace(
                lambda x: isinstance(x, (sympy.sin, sympy.cos, sympy.tan, sympy.exp, sympy.log, sympy.tanh)),
                lambda f: f.func(*[sympy.N(a, 4) for a in f.args]),
            )
            shown = sympy.sstr(sympy.N(inner, 4))
            lines.append(f"{name}' = {shown}" + (f"  ± {eps:.3g}" if eps > 0 else ""))
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "format": _JSON_FORMAT,
            "state_names": list(self.state_names),
            "action_names": list(self.action_names),
            "exprs": [expr_to_text(e) for e in self.exprs],
            "eps": [float(x) for x in self.eps],
            "delta": self.delta,
            "confidence": self.confidence,
            "meta": self.meta,
        }

    def to_json(self) -> str:
        """A JSON text that :meth:`from_json` reads back into a model with identical predictions."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SymbolicModel":
        if not isinstance(d, Mapping):
            raise ModelError("a model file must hold a JSON object")
        if d.get("format") != _JSON_FORMAT:
            raise ModelError(f"not a velm model file (format {d.get('format')!r}, expected {_JSON_FORMAT!r})")
        for key in ("state_names", "action_names", "exprs", "eps"):
            if key not in d:
                raise ModelError(f"model file is missing the field {key!r}")
        if not isinstance(d["exprs"], list) or not all(isinstance(e, str) for e in d["exprs"]):
            raise ModelError("model file field 'exprs': expected a list of expression strings")
        meta = d.get("meta")
        if meta is not None and not isinstance(meta, Mapping):
            raise ModelError(f"model file field 'meta': expected an object, got {type(meta).__name__}")
        try:
            return cls(
                d["state_names"], d["action_names"], list(d["exprs"]), d["eps"],
                delta=d.get("delta"), confidence=d.get("confidence"), meta=dict(meta or {}),
            )
        except ExpressionError as exc:
            raise ModelError(f"model file has an unreadable expression: {exc}") from exc

    @classmethod
    def from_json(cls, text: str | bytes) -> "SymbolicModel":
        """Read a model written by :meth:`to_json` (expressions are parsed, never evaluated)."""
        return cls.from_dict(parse_json_text(text, ModelError, "model file"))
