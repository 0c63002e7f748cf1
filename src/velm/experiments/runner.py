"""Running a grid: every cell is a normal ``velm train`` run directory under ``<experiment>/cells/<id>``.

Backends: ``local`` (a process pool sized to the cores, each run single-threaded) and ``ray`` (one Ray task per
cell, against a running cluster given by address, or a local instance started for the experiment). A cell that
fails is retried (``retries`` times, default once); a grid can be resumed: finished cells are never re-run and
a cell killed half-way continues from its own last checkpoint.

Local workers end with their driver: on Linux the kernel kills them when it dies (``PR_SET_PDEATHSIG``), and
every worker also polls its parent once a second, so a driver killed with SIGKILL leaves no orphan worker
behind; the next driver resumes each cell from its own last checkpoint.
"""

from __future__ import annotations

import enum
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from velm.errors import ConfigError
from velm.experiments.grid import Cell, Grid, check_workers, grid_from_dict, load_grid
from velm.train.lock import DirectoryLock
from velm.train.rundir import atomic_write, usable_root

__all__ = ["run", "CellStatus", "CellOutcome", "ExperimentResult", "cell_finished", "cell_spec", "SPEC_FILE"]

log = logging.getLogger(__name__)

ProgressFn = Callable[[dict], None]


class CellStatus(str, enum.Enum):
    """How a cell of a grid ended in this driver session (the ``status`` of status.json)."""

    FINISHED = "finished"
    FAILED = "failed"
    SKIPPED = "skipped (already finished)"
    #: finished earlier with other settings than the grid now gives the cell: kept as it is, not re-run
    STALE = "kept: finished with other settings"

    def __str__(self) -> str:
        return self.value


@dataclass
class CellOutcome:
    id: str
    status: CellStatus
    attempts: int
    seconds: float
    error: str = ""


@dataclass
class ExperimentResult:
    path: Path
    grid: Grid
    outcomes: list[CellOutcome] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def failed(self) -> list[CellOutcome]:
        """The cells that failed, and the finished cells whose settings are no longer the grid's (stale)."""
        return [o for o in self.outcomes if o.status in (CellStatus.FAILED, CellStatus.STALE)]


def cell_finished(cell_dir: Path) -> bool:
    """A cell is finished when its run wrote its summary and its final checkpoint says so."""
    try:
        state = json.loads((cell_dir / "checkpoint" / "state.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return bool(state.get("finished")) and (cell_dir / "summary.json").is_file()


#: what a finished cell was run with (benchmark, method, seed, preset, overrides), written by the driver
SPEC_FILE = "grid_cell.json"


def cell_spec(cell: Cell) -> dict:
    """The settings of a cell as the grid gives them, in the JSON form ``SPEC_FILE`` holds."""
    return json.loads(json.dumps({"benchmark": cell.benchmark, "method": cell.method, "seed": cell.seed,
                                  "preset": cell.preset, "overrides": dict(cell.overrides)}, sort_keys=True))


def _stale_reason(cell: Cell, d: Path) -> str:
    """Why the finished cell ``d`` no longer has the grid's settings ("" when it has them, or when it predates
    ``SPEC_FILE`` and cannot tell)."""
    try:
        saved = json.loads((d / SPEC_FILE).read_text())
    except FileNotFoundError:
        return ""
    except (OSError, ValueError) as exc:
        return f"its {SPEC_FILE} cannot be read ({exc})"
    want = cell_spec(cell)
    if saved == want:
        return ""
    keys = sorted(k for k in want if k != "overrides" and saved.get(k) != want[k])
    old, new = saved.get("overrides") or {}, want["overrides"]
    keys += sorted(f"overrides.{k}" for k in set(old) | set(new) if old.get(k) != new.get(k))
    return (f"it finished with other settings than the grid now gives it ({', '.join(keys) or 'unreadable'} "
            f"differ); it is kept as it is: move {d} away to run it with the new settings")


def _write_spec(cell: Cell, d: Path) -> None:
    atomic_write(d / SPEC_FILE, json.dumps(cell_spec(cell), indent=1, sort_keys=True))


#: seconds between two checks of a worker that its driver is still alive
_PARENT_POLL_S = 1.0
#: how long a cell waits for a run directory still locked by a worker of a driver that just died
_LOCK_WAIT_S = 30.0


def _end_with_driver(driver_pid: int) -> None:
    """Make this worker process end when its driver ``driver_pid`` does (the pool's initializer)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)   # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):   # no libc prctl: the poll below still ends the worker
            pass
    if os.getppid() != driver_pid:          # the driver died before the request above took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(_PARENT_POLL_S)
            if os.getppid() != driver_pid:
                os._exit(1)

    threading.Thread(target=watch, name="velm-driver-watch", daemon=True).start()


def _wait_for_cell(d: Path, seconds: float = _LOCK_WAIT_S) -> None:
    """Wait (up to ``seconds``) until no other process holds the cell's run directory: a worker of a driver
    killed a moment ago may still be ending. After that, ``train`` reports a holder that stays."""
    if not d.is_dir():
        return
    deadline = time.monotonic() + seconds
    while True:
        try:
            with DirectoryLock(d, "run directory"):
                return
        except ConfigError:
            if time.monotonic() > deadline:
                return
            time.sleep(0.2)


def _run_cell(cell_dict: dict, cell_dir: str) -> dict:
    """Run (or continue) one cell in this process, single-threaded. Returns a JSON-able outcome."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    from velm.train import train

    t0 = time.perf_counter()
    d = Path(cell_dir)
    _wait_for_cell(d)
    if d.exists() and not (d / "config.json").is_file():
        shutil.rmtree(d)  # killed before its config was written: nothing of value inside
    try:
        train(cell_dict["benchmark"], cell_dict["preset"], cell_dict["seed"], method=cell_dict["method"],
              run_dir=d, overrides={**cell_dict["overrides"], "torch_threads": 1})
        return {"ok": True, "seconds": time.perf_counter() - t0, "error": ""}
    except Exception as exc:  # a failed cell is reported, never allowed to take the grid down
        return {"ok": False, "seconds": time.perf_counter() - t0,
                "error": f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"}


def _read_status(path: Path) -> dict[str, dict]:
    try:
        return json.loads((path / "status.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _write_status(path: Path, outcomes: dict[str, CellOutcome], earlier: dict[str, dict]) -> None:
    """status.json: one record per cell; a cell skipped because it finished earlier keeps its earlier record
    (its attempts and seconds), so resuming a grid never loses them."""
    records = {}
    for k, v in outcomes.items():
        old = earlier.get(k)
        keep = v.status in (CellStatus.SKIPPED, CellStatus.STALE) and old \
            and old.get("status") == CellStatus.FINISHED.value
        records[k] = old if keep else {**asdict(v), "status": v.status.value}
        if v.status is CellStatus.STALE:     # the finished run's record stays; why it is not the grid's is added
            records[k] = {**records[k], "stale": v.error}
    atomic_write(path / "status.json", json.dumps(records, indent=2))


def _local_backend(jobs: list[tuple[Cell, Path]], workers: int, submit_done: Callable):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # torch and fork do not mix
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_end_with_driver,
                             initargs=(os.getpid(),)) as pool:
        pending = {}
        queue = list(jobs)
        while queue or pending:
            while queue and len(pending) < workers:
                cell, d = queue.pop(0)
                fut = pool.submit(_run_cell, _cell_dict(cell), str(d))
                pending[fut] = (cell, d)
                submit_done("started", cell, None)
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for fut in done:
                cell, d = pending.pop(fut)
                try:
                    out = fut.result()
                except Exception as exc:  # the worker process itself died
                    out = {"ok": False, "seconds": 0.0, "error": f"worker died: {exc}"}
                retry = submit_done("done", cell, out)
                if retry:
                    queue.append((cell, d))


def _ray_backend(jobs: list[tuple[Cell, Path]], grid: Grid, workers: int, submit_done: Callable):
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("the ray backend needs Ray: pip install 'velm[ray]'") from exc
    started_here = False
    if not ray.is_initialized():
        if grid.ray_address:
            ray.init(address=grid.ray_address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
            started_here = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_run_cell)
        pending: dict[Any, tuple[Cell, Path]] = {}
        queue = list(jobs)
        while queue or pending:
            while queue:
                cell, d = queue.pop(0)
                pending[remote.remote(_cell_dict(cell), str(d))] = (cell, d)
                submit_done("started", cell, None)
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                cell, d = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except Exception as exc:  # the task's worker died
                    out = {"ok": False, "seconds": 0.0, "error": f"ray task failed: {exc}"}
                if submit_done("done", cell, out):
                    queue.append((cell, d))
    finally:
        if started_here:
            ray.shutdown()


def _cell_dict(cell: Cell) -> dict:
    return {"benchmark": cell.benchmark, "method": cell.method, "seed": cell.seed, "preset": cell.preset,
            "overrides": dict(cell.overrides)}


def run(grid: Grid | str | Path | dict, out: str | Path = "experiments", *, backend: str | None = None,
        workers: int | None = None, progress: ProgressFn | None = None) -> ExperimentResult:
    """Run every unfinished cell of ``grid`` into ``out/<grid name>`` and return the outcomes.

    Running the same grid into the same directory again resumes it: finished cells are skipped. The
    experiment directory is locked while the grid runs: a second driver on it gets a ConfigError.
    """
    if isinstance(grid, (str, Path)):
        grid = load_grid(grid)
    elif isinstance(grid, dict):
        grid = grid_from_dict(grid)
    backend = backend or grid.backend
    workers = check_workers(workers) or grid.workers or max(1, os.cpu_count() or 1)
    root = usable_root(Path(out) / grid.name, "the experiment directory")
    usable_root(root / "cells", "the experiment's cells directory")
    with DirectoryLock(root, "experiment directory"):
        return _run_grid(grid, root, backend, workers, progress)


def _run_grid(grid: Grid, root: Path, backend: str, workers: int, progress: ProgressFn | None) -> ExperimentResult:
    saved = root / "grid.json"
    if saved.exists():
        old = json.loads(saved.read_text())
        if old["benchmarks"] != list(grid.benchmarks) or old["methods"] != list(grid.methods) or \
                old["preset"] != grid.preset or old["overrides"] != dict(grid.overrides):
            log.warning("the grid in %s changed since it was first run; finished cells keep their old settings", root)
    saved.write_text(json.dumps(grid.to_dict(), indent=2))
    notify = progress or (lambda e: None)
    t0 = time.perf_counter()
    outcomes: dict[str, CellOutcome] = {}
    earlier = _read_status(root)
    jobs = []
    for cell in grid.cells():
        d = root / "cells" / cell.id
        if cell_finished(d):
            stale = _stale_reason(cell, d)
            if stale:
                log.warning("cell %s: %s", cell.id, stale)
                outcomes[cell.id] = CellOutcome(cell.id, CellStatus.STALE, 0, 0.0, stale)
            else:
                outcomes[cell.id] = CellOutcome(cell.id, CellStatus.SKIPPED, 0, 0.0)
        else:
            jobs.append((cell, d))
    total = len(grid.cells())
    counts = {"done": sum(1 for o in outcomes.values()), "running": 0, "failed": 0}
    attempts: dict[str, int] = {}
    cell_seconds: list[float] = []

    def submit_done(kind: str, cell: Cell, out: dict | None) -> bool:
        if kind == "started":
            attempts[cell.id] = attempts.get(cell.id, 0) + 1
            counts["running"] += 1
            notify({"kind": "started", "cell": cell.id, "total": total, **counts})
            return False
        counts["running"] -= 1
        assert out is not None
        if out["ok"]:
            _write_spec(cell, root / "cells" / cell.id)
            counts["done"] += 1
            cell_seconds.append(out["seconds"])
            outcomes[cell.id] = CellOutcome(cell.id, CellStatus.FINISHED, attempts[cell.id], out["seconds"])
            retry = False
        elif attempts[cell.id] <= grid.retries:
            log.warning("cell %s failed (attempt %d), retrying: %s", cell.id, attempts[cell.id], out["error"])
            retry = True
        else:
            counts["failed"] += 1
            outcomes[cell.id] = CellOutcome(cell.id, CellStatus.FAILED, attempts[cell.id], out["seconds"], out["error"])
            retry = False
        _write_status(root, outcomes, earlier)
        left = total - counts["done"] - counts["failed"]
        mean = sum(cell_seconds) / len(cell_seconds) if cell_seconds else None
        eta = mean * left / max(1, workers) if mean is not None else None
        notify({"kind": "done", "cell": cell.id, "ok": out["ok"], "retry": retry, "total": total,
                "eta_seconds": eta, **counts})
        return retry

    if jobs:
        if backend == "local":
            _local_backend(jobs, min(workers, len(jobs)), submit_done)
        elif backend == "ray":
            _ray_backend(jobs, grid, workers, submit_done)
        else:
            raise ConfigError(f"unknown backend {backend!r}: use 'local' or 'ray'")
    _write_status(root, outcomes, earlier)
    ordered = [outcomes[c.id] for c in grid.cells() if c.id in outcomes]
    return ExperimentResult(root, grid, ordered, time.perf_counter() - t0)
