"""A simulated kill for the training tests: the n-th real episode raises before it is recorded."""

from __future__ import annotations

import contextlib

import pytest

from velm.train import context


@contextlib.contextmanager
def killed_at_episode(monkeypatch: pytest.MonkeyPatch, n: int):
    """Within the block, the ``n``-th call of ``RunContext.record_episode`` raises KeyboardInterrupt (the
    episode is lost as in a kill); the block expects that interrupt, and the real method is back after it."""
    real_record = context.RunContext.record_episode
    calls = {"n": 0}

    def crash(self, ep, phase):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt("killed")
        real_record(self, ep, phase)

    monkeypatch.setattr(context.RunContext, "record_episode", crash)
    try:
        with pytest.raises(KeyboardInterrupt):
            yield
    finally:
        monkeypatch.setattr(context.RunContext, "record_episode", real_record)
