"""Transition data for model learning: reading, cleaning (non-finite rows, clipped successors) and splitting."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from velm.errors import ModelError

__all__ = ["TransitionArrays", "as_arrays", "CleanData", "clean", "on_clip_bound", "split"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TransitionArrays:
    states: np.ndarray  # (N, n)
    actions: np.ndarray  # (N, m)
    next_states: np.ndarray  # (N, n)

    def __len__(self) -> int:
        return self.states.shape[0]

    def subset(self, idx: np.ndarray) -> "TransitionArrays":
        return TransitionArrays(self.states[idx], self.actions[idx], self.next_states[idx])


def as_arrays(transitions: Any, n_state: int | None = None, n_action: int | None = None) -> TransitionArrays:
    """Accept a ``Transitions`` object (``.states``, ``.actions``, ``.next_states``), a mapping with those keys,
    or a tuple ``(S, A, S_next)``; return float arrays of shapes (N, n), (N, m), (N, n)."""
    if isinstance(transitions, TransitionArrays):
        S, A, S2 = transitions.states, transitions.actions, transitions.next_states
    elif isinstance(transitions, dict):
        try:
            S, A, S2 = transitions["states"], transitions["actions"], transitions["next_states"]
        except KeyError as exc:
            raise ModelError(f"transition mapping lacks the key {exc}; need states, actions, next_states") from exc
    elif isinstance(transitions, (tuple, list)) and len(transitions) == 3:
        S, A, S2 = transitions
    elif all(hasattr(transitions, k) for k in ("states", "actions", "next_states")):
        S, A, S2 = transitions.states, transitions.actions, transitions.next_states
    else:
        raise ModelError(
            "transitions must have states, actions and next_states (a velm Transitions, a dict or a 3-tuple), "
            f"got {type(transitions).__name__}"
        )
    try:
        S = np.asarray(S, dtype=float)
        A = np.asarray(A, dtype=float)
        S2 = np.asarray(S2, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"transitions must be numeric arrays: {exc}") from exc
    if A.ndim == 1:
        A = A[:, None]
    if S.ndim != 2 or S2.shape != S.shape or A.ndim != 2 or A.shape[0] != S.shape[0]:
        raise ModelError(
            f"inconsistent transition shapes: states {S.shape}, actions {A.shape}, next_states {S2.shape}; "
            "expected (N, n), (N, m), (N, n)"
        )
    if n_state is not None and S.shape[1] != n_state:
        raise ModelError(f"transitions have {S.shape[1]} state columns, the benchmark has {n_state}")
    if n_action is not None and A.shape[1] != n_action:
        raise ModelError(f"transitions have {A.shape[1]} action columns, the benchmark has {n_action}")
    return TransitionArrays(S, A, S2)


def on_clip_bound(next_states: np.ndarray, low: Any, high: Any) -> np.ndarray:
    """Rows whose successor sits on (or beyond) the state-clip box: there s' is clip(f(s, a)), not f(s, a)."""
    if low is None and high is None:
        return np.zeros(next_states.shape[0], dtype=bool)
    n = next_states.shape[1]
    lo = np.full(n, -np.inf) if low is None else np.broadcast_to(np.asarray(low, dtype=float), (n,))
    hi = np.full(n, np.inf) if high is None else np.broadcast_to(np.asarray(high, dtype=float), (n,))
    tol_lo = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0)))
    tol_hi = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(hi), hi, 0.0)))
    with np.errstate(invalid="ignore"):
        hit = (next_states <= lo + tol_lo) | (next_states >= hi - tol_hi)
    return np.any(hit, axis=1)


@dataclass(frozen=True)
class CleanData:
    data: TransitionArrays
    n_input: int
    n_nonfinite: int  # rows dropped for NaN/inf
    n_clipped: int  # rows dropped because the successor sits on the state-clip bound


def clean(raw: TransitionArrays, card: Any, max_bad_fraction: float) -> CleanData:
    """Drop (and count) non-finite rows and rows whose successor was clipped; refuse too-dirty data."""
    N = len(raw)
    if N == 0:
        raise ModelError("no transitions given: collect some episodes first")
    finite = (
        np.all(np.isfinite(raw.states), axis=1)
        & np.all(np.isfinite(raw.actions), axis=1)
        & np.all(np.isfinite(raw.next_states), axis=1)
    )
    n_bad = int(N - finite.sum())
    if n_bad / N > max_bad_fraction:
        raise ModelError(
            f"{n_bad} of {N} transitions contain NaN or inf (more than max_bad_fraction={max_bad_fraction}); "
            "check the environment or the data collection"
        )
    if n_bad:
        log.warning("dropped %d of %d transitions containing NaN or inf", n_bad, N)
    low = getattr(card, "state_clip_low", None)
    high = getattr(card, "state_clip_high", None)
    clipped = on_clip_bound(raw.next_states, low, high) & finite
    n_clip = int(clipped.sum())
    if n_clip:
        log.info("left out %d transitions whose successor sits on the state-clip bound", n_clip)
    keep = np.flatnonzero(finite & ~clipped)
    return CleanData(raw.subset(keep), N, n_bad, n_clip)


def split(n: int, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random partition of range(n) into a first part of about ``fraction * n`` indices and the rest."""
    perm = rng.permutation(n)
    k = int(round(fraction * n))
    return np.sort(perm[:k]), np.sort(perm[k:])
