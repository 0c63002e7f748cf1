"""Run directories: resolved config, metrics files, events, models, controllers, checkpoints.

Every file that a resume relies on is written atomically (temporary file + ``os.replace``) and appended rows are
flushed and fsynced, so a run killed at any point (SIGKILL included) leaves a consistent directory: the last
checkpoint (:mod:`velm.train.manifest`) names the rows of ``metrics.csv`` and ``epochs.csv`` that belong to it,
and a resume truncates any rows written after it and redoes that work. A directory that cannot be written (a
file, read-only, full) is a :class:`~velm.errors.RunDirectoryError` naming the path, before or when writing.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import logging
import os
import platform
import re
import secrets
from pathlib import Path
from typing import Any, Mapping

from velm.errors import ConfigError, RunDirectoryError

log = logging.getLogger(__name__)

__all__ = ["RunDir", "METRICS_COLUMNS", "EPOCH_COLUMNS", "versions", "json_default", "atomic_write"]

#: one row per REAL episode (model episodes never appear here)
METRICS_COLUMNS = [
    "episode", "epoch", "phase", "return", "unsafe_steps", "cumulative_unsafe_steps", "steps", "interventions",
    "intervention_rate", "model_outside", "seed",
]
#: one row per epoch (the paper's Table 2 columns and the verification outcome)
EPOCH_COLUMNS = [
    "epoch", "model_seconds", "network_seconds", "shield_seconds", "relearned", "eps_max", "delta_model",
    "confidence", "theorem1_bound", "verification", "verify_iterations", "reach_calls", "imitation_loss",
    "start", "b0_widened", "order", "tubes", "looped", "extended", "network_share", "real_episodes",
    "cumulative_unsafe_steps", "note",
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


def _write_error(path: Path, exc: OSError) -> RunDirectoryError:
    return RunDirectoryError(f"cannot write {path}: {exc.strerror or exc} (is the file system full or read-only?); "
                             "the run's last checkpoint is kept, resume it once the directory is writable")


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a fsynced temporary file and ``os.replace`` (never half written)."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise _write_error(path, exc) from None


def _append_line(path: Path, text: str) -> None:
    """Append ``text`` and fsync; a failed write is cut back to the old end (never a half row)."""
    try:
        with open(path, "a") as f:
            end = f.tell()
            try:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            except OSError:
                f.truncate(end)
                raise
    except OSError as exc:
        raise _write_error(path, exc) from None


def usable_root(root: str | Path, what: str = "--out") -> Path:
    """``root`` as a directory velm can create run directories in (created if needed), else a RunDirectoryError
    saying why not: a file, not writable, or not creatable."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise RunDirectoryError(f"{what} {root} is a file, not a directory; give a directory")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirectoryError(f"{what} {root}: cannot create the directory: {exc.strerror or exc}") from None
    if not os.access(root, os.W_OK | os.X_OK):
        raise RunDirectoryError(f"{what} {root} is not writable (read-only file system or no permission); "
                                "give a writable directory")
    return root


class RunDir:
    """One run's directory. Create with :meth:`create` (never collides) or open with :meth:`open` to resume."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._headers: dict[str, list[str]] = {}    # the header each CSV file was created with
        self._warned: set[str] = set()
        try:
            for sub in ("models", "controllers", "checkpoint", "plots"):
                (self.path / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _write_error(self.path / sub, exc) from None

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(cls, root: str | Path, label: str) -> "RunDir":
        """A fresh directory ``root/<label>-<time>-<random>``; concurrent runs get different names. The label
        (from a card's name) is reduced to letters, digits and ``_.+-``, so that the directory stays in root."""
        label = re.sub(r"[^A-Za-z0-9_.+-]", "_", label).lstrip(".") or "run"
        root = usable_root(root)
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        for _ in range(100):
            p = root / f"{label}-{stamp}-{secrets.token_hex(3)}"
            try:
                p.mkdir()  # atomic: fails if another process took the name
            except FileExistsError:
                continue
            except OSError as exc:
                raise _write_error(p, exc) from None
            return cls._initialised(p)
        raise ConfigError(f"could not create a unique run directory under {root}")

    @classmethod
    def create_at(cls, path: str | Path) -> "RunDir":
        """A fresh run directory at exactly ``path`` (an experiment's cell); fails if it already holds files."""
        p = Path(path)
        usable_root(p.parent, "the directory")
        try:
            p.mkdir()
        except FileExistsError:
            if not p.is_dir():
                raise RunDirectoryError(f"{p} is a file, not a run directory") from None
            if any(p.iterdir()):
                raise ConfigError(f"{p} already exists and is not empty; resume it instead") from None
        except OSError as exc:
            raise _write_error(p, exc) from None
        return cls._initialised(p)

    @classmethod
    def _initialised(cls, p: Path) -> "RunDir":
        """A new run directory with the CSV headers and an empty event log; removed again when it cannot be
        written (it holds nothing yet), so that no half-made directory is left to resume."""
        try:
            rd = cls(p)
            for name, cols in (("metrics.csv", METRICS_COLUMNS), ("epochs.csv", EPOCH_COLUMNS)):
                atomic_write(p / name, ",".join(cols) + "\n")
            _append_line(p / "events.jsonl", "")
        except RunDirectoryError:
            import shutil

            shutil.rmtree(p, ignore_errors=True)
            raise
        return rd

    @classmethod
    def open(cls, path: str | Path) -> "RunDir":
        p = Path(path)
        if not p.is_dir():
            raise RunDirectoryError(f"{p} is not a directory (no run to resume there)")
        if not (p / "config.json").is_file():
            raise ConfigError(f"{p} is not a velm run directory (no config.json)")
        return cls(p)

    # ------------------------------------------------------------------ config
    def write_config(self, config: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> None:
        """Write config.json (once, when the run is created); when that fails (a full disk) the new directory is
        removed again, so that nothing without a configuration is left to resume."""
        d = {"config": dict(config), "versions": versions(), **(extra or {})}
        try:
            atomic_write(self.path / "config.json", json.dumps(d, indent=2))
        except RunDirectoryError:
            if not (self.path / "checkpoint" / "manifest.json").exists():
                import shutil

                shutil.rmtree(self.path, ignore_errors=True)
            raise

    def read_config(self) -> dict:
        """config.json, verified against the checkpoint manifest (when the run has one) and its structure checked
        (a ``config`` and a ``card`` object); a damaged file is a RunDirectoryError naming it."""
        from velm.train import manifest

        path = self.path / "config.json"
        m = manifest.load(self.path)
        if m is not None and "config.json" in m["files"]:
            manifest.verify_file(self.path, "config.json", m["files"]["config.json"], roll_forward=False)
        try:
            d = json.loads(path.read_bytes().decode("utf-8"))
        except OSError as exc:
            raise RunDirectoryError(f"cannot read {path}: {exc.strerror or exc}") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RunDirectoryError(f"{path} is corrupt or truncated (not JSON: {exc}); not used") from None
        if not (isinstance(d, dict) and isinstance(d.get("config"), dict) and isinstance(d.get("card"), dict)):
            raise RunDirectoryError(f"{path} is not a velm run configuration (needs 'config' and 'card' objects)")
        return d

    # ------------------------------------------------------------------ rows
    def _header(self, name: str, columns: list[str]) -> list[str]:
        """The columns of ``name`` as its first line names them (``columns`` for a missing or empty file)."""
        if name not in self._headers:
            try:
                with open(self.path / name, newline="") as f:
                    first = f.readline()
            except OSError:
                first = ""
            self._headers[name] = next(csv.reader([first])) if first.strip() else list(columns)
        return self._headers[name]

    def _append(self, name: str, columns: list[str], row: Mapping[str, Any]) -> None:
        unknown = set(row) - set(columns)
        if unknown:
            raise ConfigError(f"{name}: unknown column(s) {sorted(unknown)}")
        # a run created by an older velm (resumed here) keeps its file's columns: rows follow its header, never
        # shifted under it; a column the file lacks is not written (the checkpoint's byte counts forbid
        # rewriting the header)
        header = self._header(name, columns)
        missing = [k for k in columns if k not in header and row.get(k, "") != ""]
        if missing and name not in self._warned:
            self._warned.add(name)
            log.warning("%s was written by an older velm without the column(s) %s; they are not recorded", name,
                        ", ".join(missing))
        buf = io.StringIO()
        csv.DictWriter(buf, fieldnames=header, lineterminator="\n").writerow(
            {k: _fmt(row.get(k, "")) for k in header}
        )
        _append_line(self.path / name, buf.getvalue())

    def append_metrics(self, row: Mapping[str, Any]) -> None:
        self._append("metrics.csv", METRICS_COLUMNS, row)

    def append_epoch(self, row: Mapping[str, Any]) -> None:
        self._append("epochs.csv", EPOCH_COLUMNS, row)

    def rows(self, name: str) -> list[dict[str, str]]:
        with open(self.path / name, newline="") as f:
            return list(csv.DictReader(f))

    def keep_bytes(self, name: str, size: int) -> int:
        """Keep the first ``size`` bytes of ``name`` (the rows a checkpoint committed); return how many rows were
        dropped after them (a row cut by a kill counts as one)."""
        data = (self.path / name).read_bytes()
        tail = data[size:]
        dropped = tail.count(b"\n") + (0 if not tail or tail.endswith(b"\n") else 1)
        if tail:
            atomic_write(self.path / name, data[:size].decode("utf-8"))
        return dropped

    def reset_rows(self, name: str, columns: list[str]) -> int:
        """Only the header of ``name`` (a run resumed before its first checkpoint); return the rows dropped."""
        try:
            dropped = sum(1 for ln in (self.path / name).read_bytes().split(b"\n")[1:] if ln)
        except OSError:
            dropped = 0
        atomic_write(self.path / name, ",".join(columns) + "\n")
        self._headers[name] = list(columns)
        return dropped

    def event(self, kind: str, **data: Any) -> None:
        """One line of ``events.jsonl``."""
        line = json.dumps({"time": _dt.datetime.now().isoformat(timespec="seconds"), "event": kind, **data},
                          default=json_default)
        _append_line(self.path / "events.jsonl", line + "\n")

    # ------------------------------------------------------------------ files
    def write_json(self, relpath: str, obj: Any) -> Path:
        p = self.path / relpath
        _mkdir(p.parent)
        atomic_write(p, json.dumps(obj, default=json_default))
        return p

    def write_text(self, relpath: str, text: str) -> Path:
        p = self.path / relpath
        _mkdir(p.parent)
        atomic_write(p, text)
        return p

    def read_json(self, relpath: str) -> Any:
        return json.loads((self.path / relpath).read_text())

    def exists(self, relpath: str) -> bool:
        return (self.path / relpath).exists()


def _mkdir(p: Path) -> None:
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _write_error(p, exc) from None


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, bool):
        return int(v)
    return v


def json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
