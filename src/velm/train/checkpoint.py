"""Checkpoints: the real data, the agent, the counters, the method's own state and the RNG states, written at
the end of every epoch; restoring them puts a run back where its last checkpoint left it.

``checkpoint/state.json`` holds the shared counters (:class:`~velm.train.records.RunState`), the fields of the
method's state dataclass next to them, and the numpy and torch RNG states. The rows of metrics.csv and
epochs.csv written after the checkpoint are dropped on restore (their epoch is redone).
"""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any

import numpy as np

from velm.benchmarks import Transitions
from velm.train.agent import save_sac
from velm.train.records import RunState

__all__ = ["save", "restore_shared", "truncate_rows"]

_STATE = "checkpoint/state.json"


def save(ctx, method_state: Any) -> None:
    """Write the checkpoint of ``ctx`` and ``method_state`` (a dataclass); each file atomically, state last."""
    import torch

    rd = ctx.rd
    tmp = rd.path / "checkpoint" / "data.tmp.npz"
    np.savez(tmp, **{k: getattr(ctx.data, k) for k in ctx.data.__dataclass_fields__})
    tmp.replace(rd.path / "checkpoint" / "data.npz")
    save_sac(ctx)
    extra = {"rng": ctx.rng.bit_generator.state, "torch_rng": torch.get_rng_state().tolist()}
    rd.write_json(_STATE, {**asdict(ctx.state), **asdict(method_state), **extra})


def restore_shared(ctx) -> dict | None:
    """Restore counters, RNG states and data into ``ctx``; returns the saved fields that belong to the method
    (None when the run was killed before its first checkpoint: it starts from scratch in the same directory)."""
    import torch

    rd = ctx.rd
    if not rd.exists(_STATE):
        return None
    d = rd.read_json(_STATE)
    rng_state, torch_rng = d.pop("rng"), d.pop("torch_rng")
    shared = {f.name for f in fields(RunState)}
    ctx.state = RunState(**{k: v for k, v in d.items() if k in shared})
    ctx.rng.bit_generator.state = rng_state
    torch.set_rng_state(torch.tensor(torch_rng, dtype=torch.uint8))
    with np.load(rd.path / "checkpoint" / "data.npz") as z:
        ctx.data = Transitions(**{k: z[k] for k in z.files})
    return {k: v for k, v in d.items() if k not in shared}


def truncate_rows(ctx) -> None:
    """Drop the metrics and epochs rows written after the restored checkpoint, and log the resume."""
    rd, st = ctx.rd, ctx.state
    dropped_m = rd.truncate_rows("metrics.csv", st.episodes_done)
    dropped_e = rd.truncate_rows("epochs.csv", st.epochs_done)
    rd.event("resume", epoch=st.epoch, episodes_done=st.episodes_done,
             dropped_metrics_rows=dropped_m, dropped_epoch_rows=dropped_e)
