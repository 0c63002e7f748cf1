"""Run directories: resolved config, metrics files, events, models, controllers, checkpoints.

Every file that a resume relies on is written atomically (temporary file + ``os.replace``) and appended rows are
flushed and fsynced, so a run killed at any point (SIGKILL included) leaves a consistent directory: the last
checkpoint names how many rows of ``metrics.csv`` and ``epochs.csv`` belong to it, and a resume truncates any
rows written after it and redoes that work.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import os
import platform
import re
import secrets
from pathlib import Path
from typing import Any, Mapping

from velm.errors import ConfigError

__all__ = ["RunDir", "METRICS_COLUMNS", "EPOCH_COLUMNS", "versions"]

#: one row per REAL episode (model episodes never appear here)
METRICS_COLUMNS = [
    "episode", "epoch", "phase", "return", "unsafe_steps", "cumulative_unsafe_steps", "steps", "interventions",
    "intervention_rate", "model_outside", "seed",
]
#: one row per epoch (the paper's Table 2 columns and the verification outcome)
EPOCH_COLUMNS = [
    "epoch", "model_seconds", "network_seconds", "shield_seconds", "relearned", "eps_max", "delta_model",
    "confidence", "theorem1_bound", "verification", "verify_iterations", "reach_calls", "imitation_loss",
    "order", "real_episodes", "cumulative_unsafe_steps", "note",
]


def versions() -> dict[str, str]:
    """Versions of Python and of the libraries that decide a run's numbers."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for mod in ("velm", "numpy", "scipy", "sympy", "torch", "stable_baselines3", "gymnasium", "pyoperon"):
        try:
            m = __import__(mod)
            out[mod] = str(getattr(m, "__version__", "unknown"))
        except Exception:  # an optional library that is absent is simply not listed
            continue
    return out


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class RunDir:
    """One run's directory. Create with :meth:`create` (never collides) or open with :meth:`open` to resume."""

    def __init__(self, path: Path):
        self.path = Path(path)
        for sub in ("models", "controllers", "checkpoint", "plots"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(cls, root: str | Path, label: str) -> "RunDir":
        """A fresh directory ``root/<label>-<time>-<random>``; concurrent runs get different names. The label
        (from a card's name) is reduced to letters, digits and ``_.+-``, so that the directory stays in root."""
        label = re.sub(r"[^A-Za-z0-9_.+-]", "_", label).lstrip(".") or "run"
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        for _ in range(100):
            p = root / f"{label}-{stamp}-{secrets.token_hex(3)}"
            try:
                p.mkdir()  # atomic: fails if another process took the name
            except FileExistsError:
                continue
            return cls._initialised(p)
        raise ConfigError(f"could not create a unique run directory under {root}")

    @classmethod
    def create_at(cls, path: str | Path) -> "RunDir":
        """A fresh run directory at exactly ``path`` (an experiment's cell); fails if it already holds files."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        try:
            p.mkdir()
        except FileExistsError:
            if any(p.iterdir()):
                raise ConfigError(f"{p} already exists and is not empty; resume it instead") from None
        return cls._initialised(p)

    @classmethod
    def _initialised(cls, p: Path) -> "RunDir":
        """A new run directory with the CSV headers and an empty event log."""
        rd = cls(p)
        for name, cols in (("metrics.csv", METRICS_COLUMNS), ("epochs.csv", EPOCH_COLUMNS)):
            _atomic_write(p / name, ",".join(cols) + "\n")
        (p / "events.jsonl").touch()
        return rd

    @classmethod
    def open(cls, path: str | Path) -> "RunDir":
        p = Path(path)
        if not (p / "config.json").is_file():
            raise ConfigError(f"{p} is not a velm run directory (no config.json)")
        return cls(p)

    # ------------------------------------------------------------------ config
    def write_config(self, config: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> None:
        d = {"config": dict(config), "versions": versions(), **(extra or {})}
        _atomic_write(self.path / "config.json", json.dumps(d, indent=2))

    def read_config(self) -> dict:
        return json.loads((self.path / "config.json").read_text())

    # ------------------------------------------------------------------ rows
    def _append(self, name: str, columns: list[str], row: Mapping[str, Any]) -> None:
        unknown = set(row) - set(columns)
        if unknown:
            raise ConfigError(f"{name}: unknown column(s) {sorted(unknown)}")
        buf = io.StringIO()
        csv.DictWriter(buf, fieldnames=columns, lineterminator="\n").writerow(
            {k: _fmt(row.get(k, "")) for k in columns}
        )
        with open(self.path / name, "a") as f:
            f.write(buf.getvalue())
            f.flush()
            os.fsync(f.fileno())

    def append_metrics(self, row: Mapping[str, Any]) -> None:
        self._append("metrics.csv", METRICS_COLUMNS, row)

    def append_epoch(self, row: Mapping[str, Any]) -> None:
        self._append("epochs.csv", EPOCH_COLUMNS, row)

    def rows(self, name: str) -> list[dict[str, str]]:
        with open(self.path / name, newline="") as f:
            return list(csv.DictReader(f))

    def truncate_rows(self, name: str, keep: int) -> int:
        """Keep the header and the first ``keep`` complete rows; return how many rows were dropped."""
        with open(self.path / name) as f:
            lines = f.read().split("\n")
        header, body = lines[0], [ln for ln in lines[1:] if ln]
        # a row cut by a kill has no newline at the end: csv rows here never contain newlines
        dropped = max(0, len(body) - keep)
        _atomic_write(self.path / name, "\n".join([header, *body[:keep]]) + "\n")
        return dropped

    def event(self, kind: str, **data: Any) -> None:
        """One line of ``events.jsonl``."""
        line = json.dumps({"time": _dt.datetime.now().isoformat(timespec="seconds"), "event": kind, **data},
                          default=_json_default)
        with open(self.path / "events.jsonl", "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    # ------------------------------------------------------------------ files
    def write_json(self, relpath: str, obj: Any) -> Path:
        p = self.path / relpath
        p.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(p, json.dumps(obj, default=_json_default))
        return p

    def write_text(self, relpath: str, text: str) -> Path:
        p = self.path / relpath
        p.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(p, text)
        return p

    def read_json(self, relpath: str) -> Any:
        return json.loads((self.path / relpath).read_text())

    def exists(self, relpath: str) -> bool:
        return (self.path / relpath).exists()


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, bool):
        return int(v)
    return v


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
