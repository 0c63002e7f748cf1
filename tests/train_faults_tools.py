"""Kills for the training tests: a simulated one (the n-th real episode raises before it is recorded) and a real
SIGKILL of the ``velm train`` command followed by ``--resume``."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


def sigkill_then_resume(benchmark: str, method: str, seed: int, overrides: dict, out: Path,
                        episodes: int = 3) -> Path:
    """Run ``velm train`` as a command, SIGKILL it once its checkpoint records ``episodes`` real episodes
    (before it finished), then ``velm train --resume`` it to the end; return the run directory."""
    args = [sys.executable, "-m", "velm.cli", "train", benchmark, "--method", method, "--seed", str(seed)]
    for k, v in overrides.items():
        args += ["--set", f"{k}={v}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([*args, "--out", str(out)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    run_dir, deadline = None, time.time() + 240
    try:
        while time.time() < deadline and proc.poll() is None:
            dirs = list(out.glob(f"{benchmark}-{method}-s{seed}-*"))
            if dirs and (dirs[0] / "checkpoint" / "state.json").exists():
                run_dir = dirs[0]
                try:
                    if json.loads((run_dir / "checkpoint" / "state.json").read_text())["episodes_done"] >= episodes:
                        break
                except (ValueError, KeyError):
                    pass                          # caught mid-rename: look again
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert run_dir is not None, "the run never wrote its first checkpoint"
    assert "finished" not in events_of(run_dir), "the run ended before the kill"
    subprocess.run([sys.executable, "-m", "velm.cli", "train", "--resume", str(run_dir)], env=env, check=True,
                   capture_output=True, timeout=300)
    return run_dir


def events_of(run_dir: Path) -> list[str]:
    """The event kinds of a run directory's events.jsonl, in order."""
    return [json.loads(x)["event"] for x in (run_dir / "events.jsonl").read_text().splitlines()]
