"""The checkpoint manifest: the commit point of a checkpoint and the checksums a resume verifies.

``checkpoint/manifest.json`` lists every file a resume reads back (the checkpoint's own files, config.json, the
models, the verified controllers of each epoch) with its size and sha256, and the leading bytes of metrics.csv
and epochs.csv that belong to the checkpoint (their row counts, length and sha256). Committing a checkpoint:

1. its new files are written next to their final names (``.<name>.next``), each fsynced;
2. the manifest is written atomically: this is the commit point;
3. the new files are renamed onto their final names.

A kill before step 2 leaves the previous checkpoint whole (none of its files changed); a kill after it is
completed on resume (a file whose digest is not the manifest's, next to a pending file whose digest is, is
replaced by it). Any other difference, a missing file, or a metrics file whose committed rows changed is a
:class:`~velm.errors.RunDirectoryError` naming the file and what is wrong: never a traceback, never used.
Files that legitimately change between two checkpoints (``controllers/latest.json``, ``trajectories/*.npz``) are
checked for their structure instead.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Iterable, Mapping

from velm.errors import RunDirectoryError

__all__ = ["MANIFEST", "commit", "load", "verify", "verify_file", "rows_record", "check_rows", "pending_name",
           "write_bytes", "digest"]

MANIFEST = "checkpoint/manifest.json"
_VERSION = 1
#: the metrics files whose committed rows the manifest records
ROW_FILES = ("metrics.csv", "epochs.csv")
#: files that may change between two checkpoints: the manifest records that they exist, a resume checks them
CHECKED_GLOBS = ("controllers/latest.json", "trajectories/*.npz")


def digest(data: bytes) -> dict:
    return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def pending_name(rel: str) -> str:
    """Where the next checkpoint writes ``rel`` before the commit renames it."""
    p = Path(rel)
    return str(p.with_name(f".{p.name}.next"))


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and fsync it; an OSError becomes a RunDirectoryError naming the file."""
    try:
        with open(path, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise _write_error(path, exc) from None


def _write_error(path: Path, exc: OSError) -> RunDirectoryError:
    return RunDirectoryError(f"cannot write {path}: {exc.strerror or exc} (is the file system full or read-only?); "
                             "the run's last checkpoint is kept, resume it once the directory is writable")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def rows_record(root: Path, name: str) -> dict:
    """The rows of ``name`` as they are now (all committed by the checkpoint being written)."""
    data = _read(root, name)
    return {"rows": max(0, data.count(b"\n") - 1), **digest(data)}


def commit(root: Path, new: Mapping[str, bytes], kept: Iterable[str], previous: Mapping[str, dict] | None = None
           ) -> None:
    """Commit a checkpoint: ``new`` (relative path -> content) written, every path of ``kept`` recorded as it
    is (its entry taken from ``previous`` when given there, else hashed now), the manifest written, the new files
    renamed into place."""
    files: dict[str, dict] = {}
    for rel, data in new.items():
        write_bytes(root / pending_name(rel), data)
        files[rel] = {**digest(data), "pending": pending_name(rel)}
    for rel in kept:
        if rel in files:
            continue
        if previous is not None and rel in previous:
            files[rel] = {k: v for k, v in previous[rel].items() if k != "pending"}
        elif (root / rel).is_file():
            files[rel] = digest(_read(root, rel))
    rows = {name: rows_record(root, name) for name in ROW_FILES}
    present = sorted(str(p.relative_to(root)) for g in CHECKED_GLOBS for p in root.glob(g)
                     if not p.name.startswith("."))
    body = {"version": _VERSION, "files": files, "rows": rows, "present": present}
    text = json.dumps({**body, "self_sha256": _self_digest(body)}, indent=1).encode()
    tmp = root / pending_name(MANIFEST)
    write_bytes(tmp, text)
    try:
        os.replace(tmp, root / MANIFEST)                         # the commit point
        _fsync_dir(root / "checkpoint")
        for rel in new:
            os.replace(root / pending_name(rel), root / rel)
        _fsync_dir(root / "checkpoint")
    except OSError as exc:
        raise _write_error(root / MANIFEST, exc) from None


def _self_digest(body: Mapping) -> str:
    """The manifest's digest of its own content (so that a damaged manifest is never used either)."""
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def load(root: Path) -> dict | None:
    """The manifest (None when the run has no checkpoint yet), its structure checked."""
    p = root / MANIFEST
    if not p.is_file():
        if (root / "checkpoint" / "state.json").exists():
            raise RunDirectoryError(f"{p} is missing although {root / 'checkpoint' / 'state.json'} exists: the "
                                    "manifest was deleted (or the checkpoint was written by an older velm); the "
                                    "checkpoint cannot be verified and is not used")
        return None
    try:
        m = json.loads(p.read_bytes().decode("utf-8"))
        ok = (isinstance(m, dict) and m.get("version") == _VERSION and isinstance(m.get("files"), dict)
              and isinstance(m.get("rows"), dict) and isinstance(m.get("present"), list)
              and all(isinstance(v, dict) and isinstance(v.get("size"), int) and isinstance(v.get("sha256"), str)
                      for v in [*m["files"].values(), *m["rows"].values()])
              and m.get("self_sha256") == _self_digest({k: v for k, v in m.items() if k != "self_sha256"}))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        ok = False
    if not ok:
        raise RunDirectoryError(f"{p} is corrupt or truncated (not a velm checkpoint manifest); the checkpoint "
                                "cannot be verified and is not used")
    return m


def verify_file(root: Path, rel: str, entry: Mapping, *, roll_forward: bool = True) -> None:
    """``rel`` has the size and digest of ``entry`` (completing an interrupted commit if needed), else a
    RunDirectoryError saying what is wrong with it."""
    path = root / rel
    data = path.read_bytes() if path.is_file() else None
    if data is not None and digest(data) == {"size": entry["size"], "sha256": entry["sha256"]}:
        return
    pending = entry.get("pending")
    if roll_forward and pending and (root / pending).is_file():
        if digest((root / pending).read_bytes()) == {"size": entry["size"], "sha256": entry["sha256"]}:
            os.replace(root / pending, path)   # the commit was interrupted after its manifest: complete it
            return
    if data is None:
        raise RunDirectoryError(f"{path} is missing: the checkpoint needs it (it was deleted or moved); the run "
                                "cannot be resumed from it")
    if len(data) < entry["size"]:
        what = f"truncated ({len(data)} of {entry['size']} bytes)"
    elif len(data) > entry["size"]:
        what = f"longer than the checkpoint wrote ({len(data)} instead of {entry['size']} bytes)"
    else:
        what = "corrupt (its sha256 is not the one the checkpoint wrote)"
    raise RunDirectoryError(f"{path} is {what}; the file is not used and the run cannot be resumed from it")


def check_rows(root: Path, name: str, entry: Mapping) -> int:
    """The committed rows of ``name`` are intact (its first ``entry['size']`` bytes have the recorded digest);
    returns their byte length."""
    path = root / name
    if not path.is_file():
        raise RunDirectoryError(f"{path} is missing: it holds the run's rows; the run cannot be resumed")
    data = path.read_bytes()
    head = data[: entry["size"]]
    if digest(head) != {"size": entry["size"], "sha256": entry["sha256"]}:
        what = (f"truncated ({len(data)} bytes, the checkpoint committed {entry['size']})"
                if len(data) < entry["size"] else "edited or corrupt")
        raise RunDirectoryError(f"{path} is {what}: its first {entry['rows']} rows are not the ones the checkpoint "
                                "committed; the file is not used and the run cannot be resumed")
    return entry["size"]


def verify(root: Path) -> dict | None:
    """Verify the checkpoint of the run in ``root`` (see the module docstring); None when it has none yet."""
    m = load(root)
    if m is None:
        return None
    for rel, entry in m["files"].items():
        verify_file(root, rel, entry)
    for name in ROW_FILES:
        if name not in m["rows"]:
            raise RunDirectoryError(f"{root / MANIFEST} does not record the rows of {name}; not used")
        check_rows(root, name, m["rows"][name])
    _check_structure(root, m["present"])
    return m


def _check_structure(root: Path, present: list[str]) -> None:
    """The files that may change between checkpoints: each one the checkpoint saw still exists,
    controllers/latest.json is a copy of one of the epochs' controllers, every trajectory archive loads."""
    import numpy as np

    for rel in present:
        if not (root / rel).is_file():
            raise RunDirectoryError(f"{root / rel} is missing: the checkpoint needs it (it was deleted or moved); "
                                    "the run cannot be resumed from it")
    latest = root / "controllers" / "latest.json"
    if latest.exists():
        text = latest.read_bytes()
        if not any(p.read_bytes() == text for p in (root / "controllers").glob("epoch_*.json")):
            raise RunDirectoryError(f"{latest} is corrupt or truncated: it is none of the epochs' verified "
                                    "controllers (controllers/epoch_<k>.json); the file is not used")
    for p in sorted((root / "trajectories").glob("*.npz")) if (root / "trajectories").is_dir() else []:
        if p.name.startswith("."):
            continue
        try:
            with np.load(p) as z:
                for k in z.files:
                    z[k]
        except Exception as exc:  # numpy and zipfile raise many kinds for a damaged archive
            raise RunDirectoryError(f"{p} is corrupt or truncated ({type(exc).__name__}); the file is not used") \
                from None


def _read(root: Path, rel: str) -> bytes:
    try:
        return (root / rel).read_bytes()
    except OSError as exc:
        raise RunDirectoryError(f"cannot read {root / rel}: {exc.strerror or exc}") from None
