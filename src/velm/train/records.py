"""Typed records of a run: the counters every method checkpoints and the verification outcome of an epoch."""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["RunState", "Verification"]


@dataclass
class RunState:
    """The counters every method shares (kept in checkpoint/state.json next to the method's own state)."""

    epoch: int = 0                      # the next epoch to run
    episodes_done: int = 0              # real episodes written to metrics.csv
    epochs_done: int = 0                # rows written to epochs.csv
    cumulative_unsafe: int = 0
    finished: bool = False
    stop_reason: str = ""               # why the run ended before its budget (e.g. the SAC baseline diverged)


class Verification(str, enum.Enum):
    """The ``verification`` column of epochs.csv: what an epoch's distillation and verification ended with."""

    VERIFIED = "verified"
    REUSED = "failed (previous controller reused)"
    NO_EXPLORATION = "failed (no exploration)"
    NOT_APPLICABLE = "n/a"                      # the random phase
    UNSHIELDED = "n/a (unshielded SAC)"         # a method without a shield

    def __str__(self) -> str:  # CSV cells and f-strings show the plain value
        return self.value

    @property
    def failed(self) -> bool:
        """The epoch's own controller could not be verified."""
        return self in (Verification.REUSED, Verification.NO_EXPLORATION)
