"""Card expressions compiled once into vectorised numpy functions."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import sympy

from velm.errors import ExpressionError
from velm.expr import numpy_ready, symbol

__all__ = ["compile_exprs", "Dynamics", "RewardFunction"]


def compile_exprs(exprs: Sequence[sympy.Expr], names: Sequence[str]):
    """One numpy function of ``len(names)`` array arguments returning the list of expression values.

    Common subexpressions are shared (sympy's ``cse`` inside ``lambdify``); constants become doubles here, which
    is right for simulation (the verifier encloses them exactly instead).
    """
    syms = [symbol(n) for n in names]
    try:
        return sympy.lambdify(syms, [numpy_ready(e) for e in exprs], modules="numpy", cse=True)
    except (Exception, RecursionError) as exc:  # sympy raises assorted types for unsupported constructs
        # (printing the expressions may itself fail on such input: name the first few characters only)
        shown = []
        for e in exprs:
            try:
                shown.append(sympy.sstr(e)[:80])
            except (Exception, RecursionError):
                shown.append("<unprintable>")
        raise ExpressionError(f"cannot compile expressions {shown}: {str(exc)[:200]}") from None


class Dynamics:
    """s' = f(s, a, w) of a card, vectorised over leading axes."""

    def __init__(self, card):
        self.card = card
        self.noise_names = tuple(card.noise)
        self._fn = compile_exprs(card.dynamics_exprs(), [*card.state_names, *card.action_names, *self.noise_names])

    def sample_noise(self, rng: np.random.Generator, shape: tuple[int, ...] = ()) -> np.ndarray:
        """Noise values of shape shape + (n_noise,)."""
        out = np.zeros(shape + (len(self.noise_names),))
        for i, k in enumerate(self.noise_names):
            spec = self.card.noise[k]
            if spec.kind == "normal":
                out[..., i] = rng.normal(0.0, spec.scale, size=shape)
            else:
                out[..., i] = rng.uniform(-spec.scale, spec.scale, size=shape)
        return out

    def __call__(self, s: np.ndarray, a: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        a = np.asarray(a, dtype=float)
        batch = np.broadcast_shapes(s.shape[:-1], a.shape[:-1])
        if w is None:
            w = np.zeros(batch + (len(self.noise_names),))
        args = [s[..., i] for i in range(s.shape[-1])] + [a[..., j] for j in range(a.shape[-1])]
        args += [w[..., k] for k in range(w.shape[-1])]
        with np.errstate(all="ignore"):
            vals = self._fn(*args)
        out = np.empty(batch + (len(vals),))
        for i, v in enumerate(vals):
            out[..., i] = v
        return out


class RewardFunction:
    """The card's reward, vectorised, with the per-episode sticky flags as state.

    Call :meth:`reset` at the start of each episode (``batch_shape`` for vectorised episodes), then
    ``reward(prev_s, a, next_s, cost)`` once per step; flags are updated from ``next_s`` before the reward.
    """

    def __init__(self, card):
        self.card = card
        n = card.state_names
        self._names = [*n, *(f"prev_{s}" for s in n), *card.action_names, "cost", *card.flags]
        self._fn = compile_exprs([card.reward_expr()], self._names)
        flag_exprs = card.flag_exprs()
        self._flag_fns = [compile_exprs([flag_exprs[k]], list(n)) for k in card.flags]
        self.flags = np.zeros((0,) + (len(self._flag_fns),))
        self.reset()

    def reset(self, batch_shape: tuple[int, ...] = (), mask: np.ndarray | None = None) -> None:
        """Start new episodes: all of them, or only the rows selected by the boolean ``mask`` (of
        ``batch_shape``) when the batch shape is unchanged."""
        shape = tuple(batch_shape) + (len(self._flag_fns),)
        if mask is not None and self.flags.shape == shape:
            self.flags[np.asarray(mask, dtype=bool)] = 0.0
        else:
            self.flags = np.zeros(shape)

    def __call__(self, prev_s: np.ndarray, a: np.ndarray, next_s: np.ndarray, cost: np.ndarray) -> np.ndarray:
        prev_s, a, next_s = (np.asarray(x, dtype=float) for x in (prev_s, a, next_s))
        cost = np.asarray(cost, dtype=float)
        ns = [next_s[..., i] for i in range(next_s.shape[-1])]
        for k, fn in enumerate(self._flag_fns):
            hit = np.asarray(fn(*ns)[0], dtype=float)
            self.flags[..., k] = np.maximum(self.flags[..., k], hit)
        args = ns + [prev_s[..., i] for i in range(prev_s.shape[-1])]
        args += [a[..., j] for j in range(a.shape[-1])] + [cost]
        args += [self.flags[..., k] for k in range(len(self._flag_fns))]
        with np.errstate(all="ignore"):
            r = self._fn(*args)[0]
        shape = np.broadcast_shapes(next_s.shape[:-1], cost.shape)
        return np.broadcast_to(np.asarray(r, dtype=float), shape).copy()
