"""The :class:`Spec` object: a parsed safety formula with vectorised truth, loss and sound box loss."""

from __future__ import annotations

from functools import reduce
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from velm.errors import SpecError
from velm.spec.atom import Atom
from velm.spec.parser import Tree, build

__all__ = ["Spec", "parse", "STRICT_ZERO_LOSS"]

#: the loss of a strict atom ``g < 0`` at ``g == 0`` (violated, but with no positive excess): the smallest
#: positive normal double, so that ``loss == 0`` exactly when the formula holds.
STRICT_ZERO_LOSS = float(np.finfo(np.float64).tiny)


def parse(text: str, names: Sequence[str]) -> "Spec":
    """Parse the safety formula ``text`` over the state variable ``names`` (in state-vector order)."""
    return Spec(text, names)


def _fold(tree: Tree, leaves: Sequence[np.ndarray], conj: Callable, disj: Callable) -> np.ndarray:
    if tree[0] == "atom":
        return leaves[tree[1]]
    parts = [_fold(t, leaves, conj, disj) for t in tree[1]]
    return reduce(conj if tree[0] == "and" else disj, parts)


class Spec:
    """A safety formula over named state variables, in negation normal form.

    ``text``, ``names``, ``atoms`` (tuple of :class:`Atom`), ``tree`` (``("atom", i)`` |
    ``("and", (tree, ...))`` | ``("or", (tree, ...))``). Arrays of states have shape ``(..., n)``; results have
    the leading shape ``(...)``.
    """

    def __init__(self, text: str, names: Sequence[str]):
        self.names, self.atoms, self.tree = build(text, names)
        self.text = text

    # --------------------------------------------------------------------------------- properties
    @property
    def n(self) -> int:
        """Number of state variables."""
        return len(self.names)

    @property
    def is_linear(self) -> bool:
        """True when every atom is linear (a·s + b <= 0 or < 0)."""
        return all(a.linear for a in self.atoms)

    # --------------------------------------------------------------------------------- evaluation
    def _states(self, states: ArrayLike, what: str = "states") -> np.ndarray:
        S = np.asarray(states, dtype=float)
        if S.ndim == 0 or S.shape[-1] != self.n:
            raise SpecError(
                f"{what} must have a last axis of length {self.n} ({', '.join(self.names)}), got shape {S.shape}"
            )
        return S

    def _g_list(self, S: np.ndarray) -> list[np.ndarray]:
        with np.errstate(all="ignore"):
            return [a._point(S) for a in self.atoms]

    def g_values(self, states: ArrayLike) -> np.ndarray:
        """Each atom's g at each state (double arithmetic), shape ``(..., n_atoms)``."""
        return np.stack(self._g_list(self._states(states)), axis=-1)

    def holds(self, states: ArrayLike) -> np.ndarray:
        """Whether each state satisfies the formula (bool array of shape ``(...)``); NaN atoms are false."""
        with np.errstate(all="ignore"):
            truth = [g < 0 if a.strict else g <= 0 for a, g in zip(self.atoms, self._g_list(self._states(states)))]
        return _fold(self.tree, truth, np.logical_and, np.logical_or)

    def _losses(self, gs: Sequence[np.ndarray]) -> list[np.ndarray]:
        out = []
        with np.errstate(all="ignore"):
            for a, g in zip(self.atoms, gs):
                if a.strict:
                    loss = np.where(g < 0, 0.0, np.maximum(g, STRICT_ZERO_LOSS))
                else:
                    loss = np.maximum(g, 0.0)
                out.append(np.where(np.isnan(g), np.inf, loss))
        return out

    def atom_losses(self, values: ArrayLike) -> np.ndarray:
        """Per-atom loss from values (or upper bounds) of g, shape ``(..., n_atoms)``.

        ``max(g, 0)``; a strict atom at ``g == 0`` gets :data:`STRICT_ZERO_LOSS`; NaN gets +inf.
        Non-decreasing in g, so applied to upper bounds it gives upper bounds.
        """
        return np.stack(self._losses(self._values(values)), axis=-1)

    def _values(self, values: ArrayLike) -> list[np.ndarray]:
        V = np.asarray(values, dtype=float)
        if V.ndim == 0 or V.shape[-1] != len(self.atoms):
            raise SpecError(f"expected values with a last axis of length {len(self.atoms)} (one per atom), got shape {V.shape}")
        return [V[..., i] for i in range(len(self.atoms))]

    def combine(self, values: ArrayLike) -> np.ndarray:
        """The loss tree on per-atom values of g (relu per atom, max over and, min over or), shape ``(...)``."""
        return self._combine(self._values(values))

    def _combine(self, gs: Sequence[np.ndarray]) -> np.ndarray:
        return np.asarray(_fold(self.tree, self._losses(gs), np.maximum, np.minimum))

    def loss(self, states: ArrayLike) -> np.ndarray:
        """Safety loss L(s, φ) of Definition 3 (0 exactly where :meth:`holds`), shape ``(...)``."""
        return self._combine(self._g_list(self._states(states)))

    # ------------------------------------------------------------------------------------ boxes
    def _box(self, lo: ArrayLike, hi: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        lo = self._states(lo, "lo")
        hi = self._states(hi, "hi")
        try:
            lo, hi = np.broadcast_arrays(lo, hi)
        except ValueError:
            raise SpecError(f"lo and hi do not broadcast: shapes {lo.shape} and {hi.shape}") from None
        if np.any(lo > hi):
            raise SpecError("box bounds must satisfy lo <= hi componentwise")
        return lo, hi

    def g_upper(self, lo: ArrayLike, hi: ArrayLike) -> np.ndarray:
        """Sound upper bounds of each atom's g over the boxes [lo, hi], shape ``(..., n_atoms)``.

        Each bound is >= the exact g of every real point of the box and >= the double g that
        :meth:`g_values` computes for every double point of the box.
        """
        return np.stack(self._upper_list(lo, hi), axis=-1)

    def _upper_list(self, lo: ArrayLike, hi: ArrayLike) -> list[np.ndarray]:
        lo, hi = self._box(lo, hi)
        with np.errstate(all="ignore"):
            return [a._upper(lo, hi) for a in self.atoms]

    def box_loss(self, lo: ArrayLike, hi: ArrayLike) -> np.ndarray:
        """Definition 4: an upper bound of the loss of every point of the box [lo, hi], shape ``(...)``.

        ``box_loss == 0`` implies that the formula holds on the whole box.
        """
        return self._combine(self._upper_list(lo, hi))

    # ---------------------------------------------------------------------------------- printing
    def __str__(self) -> str:
        return _show(self.tree, self.atoms, top=True)

    def __repr__(self) -> str:
        return f"Spec({self.text!r}, names={list(self.names)!r})"

    def __reduce__(self):  # the compiled evaluators are closures: pickle the source and parse it again
        return (Spec, (self.text, self.names))


def _show(tree: Tree, atoms: Sequence[Atom], top: bool = False) -> str:
    if tree[0] == "atom":
        return str(atoms[tree[1]])
    body = f" {tree[0]} ".join(_show(t, atoms) for t in tree[1])
    return body if top else f"({body})"
