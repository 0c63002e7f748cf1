"""Checkpoints: the real data, the agent, the counters, the method's own state and the states of the random
generators, written at the end of every epoch (and after every real episode a method can resume from);
restoring them puts a run back where its last checkpoint left it.

``checkpoint/state.json`` holds the shared counters (:class:`~velm.train.records.RunState`), the fields of the
method's state dataclass next to them, and the states of every random generator the next steps draw from. The
rows of metrics.csv and epochs.csv written after the checkpoint are dropped on restore (that work is redone).
"""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any

import numpy as np

from velm.benchmarks import Transitions
from velm.train.agent import save_sac
from velm.train.records import RunState

__all__ = ["save", "restore_shared", "restore_rngs", "truncate_rows"]

_STATE = "checkpoint/state.json"


def save(ctx, method_state: Any, *, agent: bool = True) -> None:
    """Write the checkpoint of ``ctx`` and ``method_state`` (a dataclass); each file atomically, state last.
    ``agent=False`` keeps the agent files of the previous checkpoint (when the agent did not change since)."""
    import torch

    rd = ctx.rd
    tmp = rd.path / "checkpoint" / "data.tmp.npz"
    np.savez(tmp, **{k: getattr(ctx.data, k) for k in ctx.data.__dataclass_fields__})
    tmp.replace(rd.path / "checkpoint" / "data.npz")
    if agent:
        save_sac(ctx)
    rd.write_json(_STATE, {**asdict(ctx.state), **asdict(method_state), "rngs": _rng_states(ctx)})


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
    """Restore the counters and the data into ``ctx``; returns the saved fields that belong to the method and
    the RNG states (for :func:`restore_rngs`), or None when the run was killed before its first checkpoint (it
    starts from scratch in the same directory)."""
    rd = ctx.rd
    if not rd.exists(_STATE):
        return None
    d = rd.read_json(_STATE)
    rngs = d.pop("rngs")
    shared = {f.name for f in fields(RunState)}
    ctx.state = RunState(**{k: v for k, v in d.items() if k in shared})
    with np.load(rd.path / "checkpoint" / "data.npz") as z:
        ctx.data = Transitions(**{k: z[k] for k in z.files})
    return {k: v for k, v in d.items() if k not in shared}, rngs


def truncate_rows(ctx) -> None:
    """Drop the metrics and epochs rows written after the restored checkpoint, and log the resume."""
    rd, st = ctx.rd, ctx.state
    dropped_m = rd.truncate_rows("metrics.csv", st.episodes_done)
    dropped_e = rd.truncate_rows("epochs.csv", st.epochs_done)
    rd.event("resume", epoch=st.epoch, episodes_done=st.episodes_done,
             dropped_metrics_rows=dropped_m, dropped_epoch_rows=dropped_e)
