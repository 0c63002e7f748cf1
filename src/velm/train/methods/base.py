"""What a training method is: a loop over the shared parts of a run, with its own checkpointed state."""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from velm.train import checkpoint
from velm.train.context import RunContext

__all__ = ["Method", "NoState", "is_nan_distribution_error"]

log = logging.getLogger(__name__)


def is_nan_distribution_error(exc: ValueError) -> bool:
    """Whether ``exc`` is torch refusing NaN parameters of an action distribution (the network diverged)."""
    return "nan" in str(exc).lower()


@dataclass
class NoState:
    """The checkpointed state of a method that keeps nothing besides the shared counters."""


class Method:
    """One training method. Subclasses set ``name`` and ``State`` and write :meth:`run`, the method's loop read
    top to bottom; they call :meth:`checkpoint` at the end of every epoch (and after every real episode they
    can resume from). :meth:`restore` brings back what
    the method keeps outside ``state`` (models, agent, controller) after the shared parts were restored."""

    name: ClassVar[str]
    State: ClassVar[type] = NoState
    #: whether the method's real episodes go through a shield (the summary then reports the intervention rate)
    shielded: ClassVar[bool] = False
    #: the verified controller whose boxes the plots draw (None: the method has none)
    verified: Any = None

    def __init__(self, ctx: RunContext):
        self.ctx = ctx
        self.state = self.initial_state()

    # what the plots read besides ``verified``
    @property
    def cfg(self):
        return self.ctx.cfg

    @property
    def card(self):
        return self.ctx.card

    def initial_state(self) -> Any:
        return self.State()

    def checkpoint(self, *, agent: bool = True) -> None:
        """Commit the run's progress (``agent=False``: the agent did not change since the last checkpoint)."""
        checkpoint.save(self.ctx, self.state, agent=agent)

    def resume(self) -> None:
        """Restore the last checkpoint of the run directory (a run killed before its first checkpoint starts
        afresh in the same directory)."""
        saved = checkpoint.restore_shared(self.ctx)
        if saved is not None:
            fields_, rngs = saved
            own = {f.name for f in fields(self.State)}
            self.state = self.State(**{k: v for k, v in fields_.items() if k in own})
            self.restore()
            checkpoint.restore_rngs(self.ctx, rngs)   # last: loading an agent re-seeds the global generators
        # rows written after the checkpoint (all of them when there is none yet) are redone, never kept twice
        checkpoint.truncate_rows(self.ctx)

    def stop(self, event: str, reason: str) -> None:
        """End the run before its budget with ``reason`` (summary.json's stop_reason), logged and recorded as
        event ``event``; the finished episodes are kept."""
        ctx, st = self.ctx, self.ctx.state
        st.stop_reason = reason
        log.warning("%s", reason)
        ctx.rd.event(event, epoch=st.epoch, episodes_done=st.episodes_done, reason=reason)

    def restore(self) -> None:
        """Reload what the method keeps outside its state (called by :meth:`resume`)."""

    def run(self) -> None:
        raise NotImplementedError
