"""Time-varying linear controllers a_t = clip(K_t s + b_t, low, high)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from velm.errors import ConfigError

__all__ = ["TimeVaryingLinear"]

_FORMAT = "velm.TimeVaryingLinear/1"


class TimeVaryingLinear:
    """``action = clip(K[t] @ s + b[t], low, high)`` with K of shape (H, m, n) and b of shape (H, m)."""

    def __init__(self, K: Any, b: Any, low: Any, high: Any):
        K = np.array(K, dtype=float)
        b = np.array(b, dtype=float)
        if K.ndim != 3:
            raise ConfigError(f"K must have shape (H, m, n), got {K.shape}")
        H, m, n = K.shape
        if b.shape != (H, m):
            raise ConfigError(f"b must have shape {(H, m)} to match K {K.shape}, got {b.shape}")
        low = np.broadcast_to(np.asarray(low, dtype=float), (m,)).copy()
        high = np.broadcast_to(np.asarray(high, dtype=float), (m,)).copy()
        if np.any(low > high):
            raise ConfigError(f"action bounds are inverted: low={low}, high={high}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(b))):
            raise ConfigError("controller gains must be finite")
        self.K, self.b, self.low, self.high = K, b, low, high

    @property
    def horizon(self) -> int:
        return self.K.shape[0]

    @property
    def n_action(self) -> int:
        return self.K.shape[1]

    @property
    def n_state(self) -> int:
        return self.K.shape[2]

    def unclipped(self, s: np.ndarray, t: int | np.ndarray) -> np.ndarray:
        """K[t] @ s + b[t] for s of shape (..., n); t an int or an integer array broadcast with s[..., 0]."""
        s = np.asarray(s, dtype=float)
        t = np.minimum(np.asarray(t), self.horizon - 1)
        Kt, bt = self.K[t], self.b[t]
        return np.einsum("...mn,...n->...m", Kt, s) + bt

    def __call__(self, s: np.ndarray, t: int | np.ndarray) -> np.ndarray:
        """The saturated action at time t (t past the horizon uses the last gain)."""
        return np.clip(self.unclipped(s, t), self.low, self.high)

    def to_dict(self) -> dict:
        return {"format": _FORMAT, "K": self.K.tolist(), "b": self.b.tolist(),
                "low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "TimeVaryingLinear":
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise ConfigError(f"not a velm controller file (expected format {_FORMAT!r})")
        return cls(d["K"], d["b"], d["low"], d["high"])

    def save(self, path: str | Path) -> None:
        """Write the controller as JSON (doubles are written with round-trip precision)."""
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> "TimeVaryingLinear":
        try:
            d = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not valid JSON: {exc}") from exc
        return cls.from_dict(d)

    @classmethod
    def constant(cls, K: Any, horizon: int, low: Any, high: Any, b: Any | None = None) -> "TimeVaryingLinear":
        """The same gain K (m, n) at every step (e.g. an LQR gain)."""
        K = np.asarray(K, dtype=float)
        m = K.shape[0]
        bb = np.zeros((horizon, m)) if b is None else np.broadcast_to(np.asarray(b, float), (horizon, m))
        return cls(np.broadcast_to(K, (horizon,) + K.shape), bb, low, high)
