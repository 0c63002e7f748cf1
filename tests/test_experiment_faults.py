"""Faults of ``velm experiment``: the driver killed with SIGKILL at random moments takes its workers with it
(no orphans), and the grid run again resumes to the same per-cell metrics.csv, byte for byte, as a grid that
was never interrupted. ``velm report`` warns about cells with duplicated or missing episodes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from velm.experiments.runner import cell_finished

MICRO = Path(__file__).resolve().parents[1] / "grids" / "micro.yaml"
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _grid(tmp_path: Path, full: bool) -> tuple[Path, dict]:
    """grids/micro.yaml (by default one benchmark and one seed of it: its velm and sac cells)."""
    raw = yaml.safe_load(MICRO.read_text())
    if not full:
        raw.update(benchmarks=["pendulum"], seeds=[0])
    p = tmp_path / "grid.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p, raw


def _command(grid: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "velm.cli", "experiment", str(grid), "--out", str(out), "--workers", "2",
            "--no-report"]


def _children(pid: int) -> set[int]:
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _rows(out: Path) -> int:
    """Real-episode rows written so far in all cells under ``out``."""
    n = 0
    for m in out.glob("*/cells/*/metrics.csv"):
        try:
            n += max(0, m.read_bytes().count(b"\n") - 1)
        except OSError:
            continue
    return n


def _under_way(out: Path) -> set[str]:
    """The cells under ``out`` that have their config.json (a cell killed before it is started afresh: nothing of
    value inside) and are not finished by the runner's own test (a summary can be written while the plots are
    still drawn): a later driver must resume each of them."""
    return {c.parent.name for c in out.glob("*/cells/*/config.json") if not cell_finished(c.parent)}


def _kill_at(grid: Path, out: Path, target: int, jitter: float, tmp_path: Path) -> tuple[set[int], set[str]]:
    """Run the driver until ``target`` real-episode rows exist under ``out`` (then ``jitter`` s more) and kill
    it with SIGKILL; return the workers seen and the cells under way at the kill. Every worker must be gone
    10 s after."""
    log = open(tmp_path / "driver.log", "w+")
    proc = subprocess.Popen(_command(grid, out), env=ENV, stdout=log, stderr=subprocess.STDOUT)
    workers: set[int] = set()
    while proc.poll() is None and _rows(out) < target:
        workers |= _children(proc.pid)
        time.sleep(0.02)
    end = time.monotonic() + jitter
    while time.monotonic() < end and proc.poll() is None:
        workers |= _children(proc.pid)
        time.sleep(0.2)
    killed = proc.poll() is None
    if killed:
        proc.kill()
        proc.wait()
    else:                    # it ended before the kill: it must have finished the grid
        log.seek(0)
        assert proc.returncode == 0, log.read()
    log.close()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)], "workers outlived their killed driver"
    # judged once every worker is gone, when no cell can change any more
    return workers, _under_way(out) if killed else set()


def _check(tmp_path: Path, kills: int, seed: int, full: bool) -> None:
    if not Path("/proc/self/stat").exists():
        pytest.skip("needs /proc to find the workers")
    grid, raw = _grid(tmp_path, full)
    subprocess.run(_command(grid, tmp_path / "whole"), env=ENV, check=True, capture_output=True, timeout=900)
    total = _rows(tmp_path / "whole")
    # the first kill right after the first real episode (its cell has episodes to go: it is under way), each
    # further one at a random point of the grid's progress (a number of real episodes written, then up to
    # 0.3 s more: mid-episode, mid-checkpoint, ...), whatever the machine's load
    rng = np.random.default_rng(seed)
    targets = [1, *rng.integers(1, total, size=kills - 1)]
    jitters = [0.0, *rng.uniform(0.0, 0.3, size=kills - 1)]
    killed_out = tmp_path / "killed"
    seen_workers, hit = 0, set[str]()
    for target, jitter in zip(targets, jitters):
        workers, cut = _kill_at(grid, killed_out, max(int(target), _rows(killed_out) + 1), float(jitter), tmp_path)
        seen_workers, hit = seen_workers + len(workers), hit | cut
    subprocess.run(_command(grid, tmp_path / "killed"), env=ENV, check=True, capture_output=True, timeout=900)
    assert seen_workers > 0
    whole, killed = tmp_path / "whole" / raw["name"] / "cells", tmp_path / "killed" / raw["name"] / "cells"
    cells = sorted(d.name for d in whole.iterdir())
    assert cells == sorted(d.name for d in killed.iterdir()) and cells
    for c in cells:
        assert (killed / c / "metrics.csv").read_bytes() == (whole / c / "metrics.csv").read_bytes(), c
        events = [json.loads(x)["event"] for x in (killed / c / "events.jsonl").read_text().splitlines()]
        assert c not in hit or "resume" in events, f"{c} was cut by a kill and never resumed"
    assert hit, "no kill hit a cell under way"


def test_killed_driver_resumes_to_the_same_cells_and_leaves_no_workers(tmp_path):
    _check(tmp_path, kills=2, seed=0, full=False)


@pytest.mark.slow
def test_five_kills_of_the_micro_grid(tmp_path):
    _check(tmp_path, kills=5, seed=1, full=True)


def test_report_warns_about_duplicated_and_missing_episodes(tmp_path, caplog):
    from velm.experiments.report import episode_index_problems, report
    from velm.train import train

    assert episode_index_problems([{"episode": str(k)} for k in range(4)]) == ""
    rows = [{"episode": str(k)} for k in (0, 1, 3, 2, 4, 3, 5, 4, 5)]
    assert "duplicated episode indices [3, 4, 5]" in episode_index_problems(rows)
    assert "missing episode indices [2]" in episode_index_problems([{"episode": "0"}, {"episode": "1"},
                                                                     {"episode": "3"}])
    cells = tmp_path / "exp" / "cells"
    for name in ("ok", "bad"):
        train("pendulum", "quick", seed=0, method="sac", run_dir=cells / name, plots=False,
              overrides={"card.horizon": 10, "real_episodes": 2, "random_episodes": 2, "episodes_per_epoch": 2, "max_epochs": 1,
                         "sac.buffer_size": 500})
    m = cells / "bad" / "metrics.csv"
    lines = m.read_text().splitlines()
    m.write_text("\n".join([*lines, lines[1]]) + "\n")          # episode 0 a second time
    with caplog.at_level("WARNING"):
        text = report(tmp_path / "exp").read_text()
    assert "cell bad: duplicated episode indices [0]" in text and "cell ok" not in text
    assert any("cell bad" in r.message for r in caplog.records)


def test_an_unusable_experiment_out_is_a_clear_error(tmp_path):
    from velm.errors import RunDirectoryError
    from velm.experiments import run
    from velm.train.lock import DirectoryLock

    grid, _ = _grid(tmp_path, full=False)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(RunDirectoryError, match="cannot create the directory"):
        run(grid, f)
    with pytest.raises(RunDirectoryError, match="cannot lock"):
        DirectoryLock(tmp_path / "missing").acquire()
