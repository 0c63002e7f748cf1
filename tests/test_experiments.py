"""Experiment grids: a micro grid with the local backend and with Ray, report, resume after a kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from velm.errors import ConfigError
from velm.experiments import grid_from_dict, report, run

MICRO = {
    "name": "micro",
    "benchmarks": ["pendulum", "acc"],
    "seeds": [0, 1],
    "methods": ["velm", "sac"],
    "preset": "quick",
    "overrides": {
        "card.horizon": 20, "real_episodes": 6, "episodes_per_epoch": 2, "max_epochs": 2, "verify_retries": 0,
        "sac.steps_per_epoch": 200, "sac.eval_every": 200, "sac.learning_starts": 50, "sac.eval_episodes": 1,
        "polish.iterations": 20, "polish.eval_every": 10,
        "sac.batch_size": 32, "sac.net_arch": "16,16", "distill.max_iters": 8,
        "distill.rollouts": 10,
    },
}


def _check_report(root: Path, benchmarks: tuple[str, ...] = ("pendulum", "acc")) -> str:
    md = report(root)
    text = md.read_text()
    for f in ("figure4.png", "figure5.png", "table1.csv", "table2.csv", "summary.csv"):
        assert (root / f).stat().st_size > 0, f
    assert "Table 1" in text and "Table 2" in text and "unsafe steps after epoch 0 across the grid" in text
    for b in benchmarks:
        assert f"| {b} | velm |" in text and f"| {b} | sac |" in text
    return text


def test_micro_grid_local_backend_and_report(tmp_path):
    result = run(MICRO, tmp_path, backend="local", workers=2)
    assert not result.failed, [o.error for o in result.failed]
    assert len(result.outcomes) == 8 and all(o.status == "finished" for o in result.outcomes)
    root = result.path
    for cell in ("pendulum-velm-s0", "acc-sac-s1"):
        d = root / "cells" / cell
        assert (d / "metrics.csv").exists() and (d / "summary.json").exists()
    _check_report(root)
    # running it again is a resume with nothing left to do
    again = run(MICRO, tmp_path, backend="local", workers=2)
    assert all(o.status.startswith("skipped") for o in again.outcomes)
    # the same directory with other settings for acc: its finished cells are kept as they are, not re-run,
    # and reported (the CLI lists them with the failures)
    acc = root / "cells" / "acc-velm-s0" / "metrics.csv"
    before = acc.read_bytes(), acc.stat().st_mtime_ns
    changed = run({**MICRO, "per_benchmark": {"acc": {"distill.rollouts": 12}}}, tmp_path, backend="local",
                  workers=2)
    status = {o.id: o.status for o in changed.outcomes}
    assert all(status[c].startswith("skipped") for c in status if c.startswith("pendulum"))
    stale = [o for o in changed.failed]
    assert sorted(o.id for o in stale) == ["acc-sac-s0", "acc-sac-s1", "acc-velm-s0", "acc-velm-s1"]
    assert all("overrides.distill.rollouts differ" in o.error and "move" in o.error for o in stale)
    assert (acc.read_bytes(), acc.stat().st_mtime_ns) == before
    record = json.loads((root / "status.json").read_text())["acc-velm-s0"]
    assert record["status"] == "finished" and "distill.rollouts" in record["stale"]


def test_killed_grid_resumes_without_rerunning_finished_cells(tmp_path):
    grid = {**MICRO, "name": "killed", "benchmarks": ["pendulum"], "seeds": [0, 1, 2]}
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(grid))
    out = tmp_path / "exp"
    cmd = [sys.executable, "-m", "velm.cli", "experiment", str(path), "--out", str(out), "--workers", "1",
           "--no-report"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    cells = out / "killed" / "cells"
    deadline = time.time() + 300
    try:
        while time.time() < deadline:
            done = [d for d in cells.glob("*") if (d / "summary.json").exists()] if cells.exists() else []
            if len(done) >= 1 or proc.poll() is not None:
                break
            time.sleep(0.3)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the whole group: the CLI and its worker processes
        proc.wait()
    finished_before = {d.name: (d / "summary.json").stat().st_mtime_ns
                       for d in cells.glob("*") if (d / "summary.json").exists()}
    assert finished_before, "no cell finished before the kill"
    assert len(finished_before) < 6, "the whole grid finished before the kill: make it longer"
    status_path = out / "killed" / "status.json"
    records_before = json.loads(status_path.read_text()) if status_path.exists() else {}
    result = run(path, out, workers=2)
    assert not result.failed
    status = {o.id: o.status for o in result.outcomes}
    for name, mtime in finished_before.items():
        assert status[name].startswith("skipped")
        assert (cells / name / "summary.json").stat().st_mtime_ns == mtime
    assert all(s in ("finished", "skipped (already finished)") for s in status.values()) and len(status) == 6
    records_after = json.loads(status_path.read_text())
    assert set(records_after) == set(status)
    for name, rec in records_before.items():   # the earlier records of finished cells survive the resume
        if rec["status"] == "finished":
            assert records_after[name] == rec
    again = run(path, out, workers=2)                # nothing left to run: every record is kept as it was
    assert all(o.status.startswith("skipped") for o in again.outcomes)
    assert json.loads(status_path.read_text()) == records_after
    assert all(r["status"] == "finished" and r["seconds"] > 0 for r in records_after.values()
               if r["id"] not in finished_before)


def test_ray_backend_runs_the_micro_grid(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'velm[ray]')")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as exc:  # pragma: no cover - depends on the machine
        pytest.skip(f"Ray cannot start on this machine: {exc}")
    try:
        # one benchmark x two seeds x both methods: every Ray worker starts a fresh interpreter (imports and the
        # compiled kernels' cache), so the local-backend test above runs the whole micro grid instead
        grid = {**MICRO, "name": "ray_micro", "benchmarks": ["pendulum"]}
        result = run(grid, tmp_path, backend="ray", workers=2)
    finally:
        ray.shutdown()
    assert not result.failed, [o.error for o in result.failed]
    assert sum(o.status == "finished" for o in result.outcomes) == 4
    _check_report(result.path, ("pendulum",))


def test_grid_validation_errors():
    with pytest.raises(ConfigError, match="unknown grid field"):
        grid_from_dict({**MICRO, "colour": 1})
    with pytest.raises(ConfigError, match="unknown method"):
        grid_from_dict({**MICRO, "methods": ["velm", "ppo"]})
    with pytest.raises(ConfigError, match="grid cell"):
        grid_from_dict({**MICRO, "overrides": {"sac.learnin_rate": 1}})
    with pytest.raises(ConfigError, match="seeds"):
        grid_from_dict({**MICRO, "seeds": []})
    with pytest.raises(ConfigError, match="pendulumm"):
        grid_from_dict({**MICRO, "benchmarks": ["pendulumm"]})
