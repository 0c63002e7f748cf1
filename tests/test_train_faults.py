"""Faults: ``velm train`` killed with SIGKILL at random moments and resumed each time ends with the same
metrics.csv, byte for byte, as the run that was never interrupted (velm and the SAC baseline)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

# a small run whose every step is deterministic given its seed (the distillation is capped by iterations only)
SETTINGS = {
    "card.horizon": 40, "real_episodes": 8, "episodes_per_epoch": 2, "max_epochs": 2, "verify_retries": 0,
    "sac.steps_per_epoch": 400, "sac.eval_every": 200, "sac.learning_starts": 100, "sac.eval_episodes": 1,
    "polish.iterations": 20, "polish.eval_every": 10,
    "sac.batch_size": 64, "sac.net_arch": "32,32", "distill.max_iters": 5, "distill.max_seconds": 10_000,
    "distill.rollouts": 20,
}
# the SAC baseline: every real episode is one learn call, committed with the agent and its replay buffer
SAC_SETTINGS = {
    "card.horizon": 40, "real_episodes": 10, "episodes_per_epoch": 3, "max_epochs": 4, "sac.learning_starts": 60,
    "sac.batch_size": 64, "sac.net_arch": "32,32", "sac.buffer_size": 2000,
}
METHODS = {"velm": SETTINGS, "sac": SAC_SETTINGS}
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _command(out: Path, resume: Path | None = None, method: str = "velm") -> list[str]:
    if resume is not None:
        return [sys.executable, "-m", "velm.cli", "train", "--resume", str(resume)]
    args = [sys.executable, "-m", "velm.cli", "train", "pendulum", "--out", str(out), "--seed", "1",
            "--method", method]
    for k, v in METHODS[method].items():
        args += ["--set", f"{k}={v}"]
    return args


def _run_to_end(out: Path, resume: Path | None = None, method: str = "velm") -> None:
    subprocess.run(_command(out, resume, method), env=ENV, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.PIPE, timeout=600)


def _killed_run(out: Path, delays: list[float], method: str = "velm") -> Path:
    """Start the run, SIGKILL it after each delay (resuming it in between), then let it finish."""
    run_dir = None
    pattern = f"pendulum-{method}-s1-*"
    for delay in delays:
        proc = subprocess.Popen(_command(out, run_dir, method), env=ENV, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        dirs = [d for d in out.glob(pattern) if (d / "config.json").exists()]
        if run_dir is None and dirs:
            run_dir = dirs[0]
        elif run_dir is None:             # killed before its run directory held a config: start afresh
            for d in out.glob(pattern):
                _remove(d)
    if run_dir is None:
        _run_to_end(out, method=method)
        run_dir = next(out.glob(pattern))
    else:
        _run_to_end(out, run_dir)
    return run_dir


def _remove(d: Path) -> None:
    import shutil

    shutil.rmtree(d, ignore_errors=True)


def _timing(out: Path, method: str) -> tuple[float, float]:
    """Seconds until an uninterrupted run has written its config, and until it ends."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(_command(out, None, method), env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    startup = None
    while proc.poll() is None:
        if startup is None and any((d / "config.json").exists() for d in out.glob("*")):
            startup = time.perf_counter() - t0
        time.sleep(0.05)
    assert proc.returncode == 0
    seconds = time.perf_counter() - t0
    return (startup if startup is not None else 0.0), seconds


def _check(tmp_path: Path, kills: int, seed: int, method: str = "velm") -> None:
    _run_to_end(tmp_path / "whole", method=method)
    reference = next((tmp_path / "whole").glob(f"pendulum-{method}-s1-*"))
    startup, seconds = _timing(tmp_path / "timing", method)
    # kills at random moments of the run itself (a process also spends its first seconds importing)
    delays = list(startup + np.random.default_rng(seed).uniform(0.05, 0.95, size=kills) * (seconds - startup))
    killed = _killed_run(tmp_path / "killed", delays, method)
    assert (killed / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    events = [json.loads(x)["event"] for x in (killed / "events.jsonl").read_text().splitlines()]
    assert events.count("resume") >= 1 and events[-1] == "finished"   # at least one kill hit the live run


def test_kills_at_random_moments_lose_and_change_nothing(tmp_path):
    _check(tmp_path, kills=2, seed=0)


def test_kills_of_the_sac_baseline_lose_and_change_nothing(tmp_path):
    _check(tmp_path, kills=2, seed=2, method="sac")


@pytest.mark.slow
def test_ten_kills_at_random_moments(tmp_path):
    _check(tmp_path, kills=10, seed=1)


@pytest.mark.slow
def test_ten_kills_of_the_sac_baseline(tmp_path):
    _check(tmp_path, kills=10, seed=3, method="sac")
