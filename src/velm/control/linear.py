"""Time-varying linear controllers a_t = clip(K_t s + b_t, low, high)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from velm.datafile import parse_json_text
from velm.errors import ConfigError

__all__ = ["TimeVaryingLinear"]

_FORMAT = "velm.TimeVaryingLinear/1"


class TimeVaryingLinear:
    """``action = clip(K[t] @ s + b[t], low, high)`` with K of shape (H, m, n) and b of shape (H, m)."""

    def __init__(self, K: Any, b: Any, low: Any, high: Any):
        K = _array(K, "K")
        b = _array(b, "b")
        if K.ndim != 3 or 0 in K.shape:
            raise ConfigError(f"K must have shape (H, m, n) with H, m, n >= 1, got {K.shape}")
        H, m, n = K.shape
        if b.shape != (H, m):
            raise ConfigError(f"b must have shape {(H, m)} to match K {K.shape}, got {b.shape}")
        low = _bound(low, m, "low")
        high = _bound(high, m, "high")
        if np.any(low > high):
            raise ConfigError(f"action bounds are inverted: low={low}, high={high}")
        if not np.all(np.isfinite(K)):
            raise ConfigError("K: controller gains must be finite")
        if not np.all(np.isfinite(b)):
            raise ConfigError("b: controller offsets must be finite")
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
        missing = [k for k in ("K", "b", "low", "high") if k not in d]
        if missing:
            raise ConfigError(f"controller file is missing the field(s) {', '.join(missing)}")
        return cls(d["K"], d["b"], d["low"], d["high"])

    @classmethod
    def from_json(cls, text: str) -> "TimeVaryingLinear":
        """A controller from the JSON text :meth:`save` writes; anything else is a ConfigError."""
        return cls.from_dict(parse_json_text(text, ConfigError, "controller file"))

    def save(self, path: str | Path) -> None:
        """Write the controller as JSON (doubles are written with round-trip precision)."""
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> "TimeVaryingLinear":
        """Read a controller written by :meth:`save`; a missing, binary or malformed file is a ConfigError naming it."""
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the controller file: {exc.strerror or exc}") from None
        try:
            return cls.from_json(data.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: the controller file is not UTF-8 text (byte {exc.start})") from None
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    @classmethod
    def constant(cls, K: Any, horizon: int, low: Any, high: Any, b: Any | None = None) -> "TimeVaryingLinear":
        """The same gain K (m, n) at every step (e.g. an LQR gain)."""
        K = _array(K, "K")
        if K.ndim != 2:
            raise ConfigError(f"K must have shape (m, n), got {K.shape}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ConfigError(f"horizon must be a positive integer, got {horizon!r}")
        m = K.shape[0]
        if b is None:
            bb = np.zeros((horizon, m))
        else:
            bb = _array(b, "b")
            try:
                bb = np.broadcast_to(bb, (horizon, m))
            except ValueError:
                raise ConfigError(f"b must broadcast to {(horizon, m)}, got shape {bb.shape}") from None
        return cls(np.broadcast_to(K, (horizon,) + K.shape), bb, low, high)


def _array(v: Any, what: str) -> np.ndarray:
    """``v`` as a float array, or a ConfigError naming ``what`` (ragged lists, strings, None)."""
    try:
        return np.array(v, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{what} must be an array of numbers, got {type(v).__name__}") from None


def _bound(v: Any, m: int, what: str) -> np.ndarray:
    """An action bound: a number or m numbers, none NaN (±inf: that side is not clipped)."""
    arr = _array(v, what)
    if arr.shape not in ((), (1,), (m,)):
        raise ConfigError(f"{what} must be a number or {m} numbers (one per action), got shape {arr.shape}")
    arr = np.broadcast_to(arr, (m,)).copy()
    if np.any(np.isnan(arr)):
        raise ConfigError(f"{what}: action bounds must be numbers (±inf for no clipping), got {arr}")
    return arr
