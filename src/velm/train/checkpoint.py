"""Checkpoints: the real data, the agent, the counters, the method's own state and the states of the random
generators, written at the end of every epoch (and after every real episode a method can resume from);
restoring them puts a run back where its last checkpoint left it.

``checkpoint/state.json`` holds the shared counters (:class:`~velm.train.records.RunState`), the fields of the
method's state dataclass next to them, and the states of every random generator the next steps draw from. The
rows of metrics.csv and epochs.csv written after the checkpoint are dropped on restore (that work is redone).

A checkpoint is committed through :mod:`velm.train.manifest` (size and sha256 of every file a resume reads back,
the committed bytes of the metrics files); a resume verifies all of it before it reads anything, so a corrupt,
truncated or missing file is a :class:`~velm.errors.RunDirectoryError` naming it, never used.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, fields
from typing import Any

import numpy as np

from velm.benchmarks import Transitions
from velm.errors import RunDirectoryError
from velm.train import manifest
from velm.train.agent import AGENT_FILES, sac_bytes
from velm.train.records import RunState
from velm.train.rundir import EPOCH_COLUMNS, METRICS_COLUMNS, json_default

__all__ = ["save", "restore_shared", "restore_rngs", "truncate_rows"]

_STATE = "checkpoint/state.json"
_DATA = "checkpoint/data.npz"
#: files written before a checkpoint and read back by a resume, recorded (hashed) by every checkpoint
_KEPT_GLOBS = ("models/*.json", "controllers/epoch_*.json", "controllers/tubes_epoch_*.json", "certificates/*.json")


def save(ctx, method_state: Any, *, agent: bool = True) -> None:
    """Commit the checkpoint of ``ctx`` and ``method_state`` (a dataclass) through the manifest.
    ``agent=False`` keeps the agent files of the previous checkpoint (when the agent did not change since)."""
    root = ctx.rd.path
    buf = io.BytesIO()
    np.savez(buf, **{k: getattr(ctx.data, k) for k in ctx.data.__dataclass_fields__})
    state = {**asdict(ctx.state), **asdict(method_state), "rngs": _rng_states(ctx)}
    new = {_DATA: buf.getvalue(), _STATE: json.dumps(state, default=json_default).encode()}
    if agent and ctx.agent is not None:
        new.update(sac_bytes(ctx.agent))
    previous = manifest.load(root)
    kept = ["config.json", *AGENT_FILES, *(str(p.relative_to(root)) for g in _KEPT_GLOBS for p in sorted(root.glob(g)))]
    # the agent's files, when not rewritten, keep their recorded digests (they are large); the rest is hashed anew
    prev = {k: v for k, v in previous["files"].items() if k in AGENT_FILES} if previous else None
    manifest.commit(root, new, kept, prev)


def _rng_states(ctx) -> dict:
    """Every generator the next steps draw from: the run's, torch's, numpy's and Python's global ones (SB3
    samples its replay batches from numpy's), and the agent's action space (its warm-up actions)."""
    import random

    import torch

    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, state, gauss = random.getstate()
    agent = ctx.agent
    return {"run": ctx.rng.bit_generator.state, "torch": torch.get_rng_state().tolist(),
            "numpy": [name, keys.tolist(), pos, has_gauss, cached], "python": [version, list(state), gauss],
            "action_space": agent.action_space.np_random.bit_generator.state if agent is not None else None}


def restore_rngs(ctx, rngs: dict) -> None:
    """Put back the generators of :func:`_rng_states`; after the agent was loaded (loading re-seeds them)."""
    import random

    import torch

    ctx.rng.bit_generator.state = rngs["run"]
    torch.set_rng_state(torch.tensor(rngs["torch"], dtype=torch.uint8))
    name, keys, pos, has_gauss, cached = rngs["numpy"]
    np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, state, gauss = rngs["python"]
    random.setstate((version, tuple(state), gauss))
    if rngs["action_space"] is not None and ctx.agent is not None:
        ctx.agent.action_space.np_random.bit_generator.state = rngs["action_space"]


def restore_shared(ctx) -> tuple[dict, dict] | None:
    """Verify the checkpoint, then restore the counters and the data into ``ctx``; returns the saved fields that
    belong to the method and the RNG states (for :func:`restore_rngs`), or None when the run was killed before
    its first checkpoint (it starts from scratch in the same directory)."""
    rd = ctx.rd
    if manifest.verify(rd.path) is None:
        return None
    path = rd.path / _STATE
    try:
        d = json.loads(path.read_bytes().decode("utf-8"))
        rngs = d.pop("rngs")
        shared = {f.name for f in fields(RunState)}
        ctx.state = RunState(**{k: v for k, v in d.items() if k in shared})
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise RunDirectoryError(f"{path} does not hold a velm checkpoint state ({exc}); not used") from None
    path = rd.path / _DATA
    try:
        with np.load(path) as z:
            ctx.data = Transitions(**{k: z[k] for k in z.files})
    except Exception as exc:  # a damaged archive raises many kinds (zipfile, pickle, ValueError)
        raise RunDirectoryError(f"{path} is not a readable transitions archive ({type(exc).__name__}); "
                                "not used") from None
    return {k: v for k, v in d.items() if k not in shared}, rngs


def truncate_rows(ctx) -> None:
    """Keep the rows of metrics.csv and epochs.csv the checkpoint committed (none without a checkpoint: a fresh
    header), dropping the rows written after it, and log the resume."""
    rd, st = ctx.rd, ctx.state
    m = manifest.load(rd.path)
    dropped = {}
    for name, cols in (("metrics.csv", METRICS_COLUMNS), ("epochs.csv", EPOCH_COLUMNS)):
        if m is None:
            dropped[name] = rd.reset_rows(name, cols)
        else:
            dropped[name] = rd.keep_bytes(name, manifest.check_rows(rd.path, name, m["rows"][name]))
    rd.event("resume", epoch=st.epoch, episodes_done=st.episodes_done,
             dropped_metrics_rows=dropped["metrics.csv"], dropped_epoch_rows=dropped["epochs.csv"])
