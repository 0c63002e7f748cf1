"""The inputs of a reachability call, checked once: every bad argument is a ``ReachError`` that names it."""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from velm.errors import ReachError
from velm.reach.options import MAX_HORIZON

__all__ = ["BatchInputs", "check_inputs"]


@dataclass(frozen=True)
class BatchInputs:
    """Validated, broadcast inputs of ``reach_batch`` for B elements: K (B, Hk, m, n), b (B, Hk, m), action bounds
    low, high (m,), initial boxes (B, n, 2), the model error eps (n,), the state clip (n,) each or None."""

    K: np.ndarray
    b: np.ndarray
    low: np.ndarray
    high: np.ndarray
    boxes: np.ndarray
    eps: np.ndarray
    clip_lo: np.ndarray | None
    clip_hi: np.ndarray | None
    horizon: int
    t0: int

    @property
    def size(self) -> int:
        return self.K.shape[0]


def _array(name: str, value: Any) -> np.ndarray:
    try:
        return np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ReachError(f"{name} must be an array of numbers ({e})") from None


def _int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ReachError(f"{name} must be an integer, got {value!r}")
    if not lo <= int(value) <= hi:
        raise ReachError(f"{name} must be in [{lo}, {hi}], got {value!r}")
    return int(value)


def _bounds(name: str, lo: Any, hi: Any, size: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Two bound vectors of length ``size`` (scalars broadcast): not NaN, lo <= hi (infinite allowed)."""
    lo_a, hi_a = _array(f"{name} (lower)", lo), _array(f"{name} (upper)", hi)
    try:
        lo_a = np.ascontiguousarray(np.broadcast_to(lo_a, (size,)))
        hi_a = np.ascontiguousarray(np.broadcast_to(hi_a, (size,)))
    except ValueError:
        raise ReachError(f"{name} must be scalars or have {size} entries ({what}), got shapes "
                         f"{np.shape(lo_a)} and {np.shape(hi_a)}") from None
    if np.any(np.isnan(lo_a)) or np.any(np.isnan(hi_a)):
        raise ReachError(f"{name} must not be NaN, got {lo_a.tolist()} and {hi_a.tolist()}")
    if np.any(lo_a > hi_a):
        raise ReachError(f"{name}: lower bounds must be <= upper bounds, got {lo_a.tolist()} and {hi_a.tolist()}")
    return lo_a, hi_a


def check_inputs(n: int, m: int, eps: Any, K: Any, b: Any, low: Any, high: Any, init_boxes: Any, horizon: Any,
                 t0: Any, state_clip: Any) -> BatchInputs:
    """Check and broadcast the arguments of ``reach_batch`` for a model with n states and m actions."""
    horizon = _int("horizon", horizon, 1, MAX_HORIZON)
    t0 = _int("t0", t0, 0, 2**62)
    K = _array("K", K)
    b = _array("b", b)
    if K.ndim == 3:
        K = K[None]
    if b.ndim == 2:
        b = b[None]
    if K.ndim != 4 or K.shape[2:] != (m, n) or K.shape[0] < 1 or K.shape[1] < 1:
        raise ReachError(f"K must have shape (B, H, {m}, {n}) or (H, {m}, {n}) for this model, got {K.shape}")
    Bn, Hk = K.shape[:2]
    if b.shape != (Bn, Hk, m):
        raise ReachError(f"b must have shape {(Bn, Hk, m)} to match K, got {b.shape}")
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(b))):
        raise ReachError("K and b must be finite")
    boxes = _array("init_boxes", init_boxes)
    if boxes.shape == (n, 2):
        boxes = np.broadcast_to(boxes, (Bn, n, 2))
    if boxes.ndim != 3 or boxes.shape[1:] != (n, 2) or boxes.shape[0] < 1:
        raise ReachError(f"init_boxes must have shape ({n}, 2) or (B, {n}, 2), got {boxes.shape}")
    if boxes.shape[0] != Bn:
        if Bn != 1:
            raise ReachError(f"{boxes.shape[0]} initial boxes for {Bn} controllers")
        Bn = boxes.shape[0]
        K = np.broadcast_to(K, (Bn,) + K.shape[1:])
        b = np.broadcast_to(b, (Bn,) + b.shape[1:])
    if not np.all(np.isfinite(boxes)):
        raise ReachError("init_boxes must be finite")
    if np.any(boxes[..., 0] > boxes[..., 1]):
        raise ReachError("init_boxes: every lower bound must be <= its upper bound")
    low_a, high_a = _bounds("low/high (action bounds)", low, high, m, "one per action")
    eps_a = _array("model eps", eps)
    try:
        eps_a = np.ascontiguousarray(np.broadcast_to(eps_a, (n,)))
    except ValueError:
        raise ReachError(f"model eps must be a scalar or have {n} entries, got shape {eps_a.shape}") from None
    if not (np.all(np.isfinite(eps_a)) and np.all(eps_a >= 0)):
        raise ReachError(f"model eps must be finite and >= 0, got {eps_a.tolist()}")
    clip_lo = clip_hi = None
    if state_clip is not None:
        try:
            lo, hi = state_clip
        except (TypeError, ValueError):
            raise ReachError("state_clip must be a pair (lower bounds, upper bounds)") from None
        clip_lo, clip_hi = _bounds("state_clip", lo, hi, n, "one per state")
    return BatchInputs(K, b, low_a, high_a, np.ascontiguousarray(boxes), eps_a, clip_lo, clip_hi, horizon, t0)
