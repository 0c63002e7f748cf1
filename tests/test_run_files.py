"""Every file a resume reads back is verified: a truncated, garbled or deleted file is a RunDirectoryError
naming it (never a traceback, never used); an interrupted commit is completed; an unusable ``--out`` is a clear
error before or when writing, and leaves nothing that resumes wrongly."""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from velm.errors import RunDirectoryError
from velm.train import manifest, train
from velm.train.rundir import RunDir

SMALL = {"card.horizon": 20, "real_episodes": 5, "random_episodes": 3, "episodes_per_epoch": 2, "max_epochs": 1,
         "verify_retries": 0, "sac.steps_per_epoch": 200, "sac.eval_every": 200, "sac.learning_starts": 50,
         "polish.iterations": 20, "polish.eval_every": 10,
         "sac.eval_episodes": 1, "sac.batch_size": 32, "sac.net_arch": "16,16", "sac.buffer_size": 2000,
         "distill.max_iters": 4, "distill.rollouts": 10}

# every file a resume reads back
FILES = ["checkpoint/manifest.json", "checkpoint/state.json", "checkpoint/data.npz", "checkpoint/sac.zip",
         "checkpoint/replay.pkl", "config.json", "metrics.csv", "epochs.csv", "models/model_0.json",
         "controllers/latest.json", "controllers/epoch_1.json", "trajectories/epoch_1.npz"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished velm run that verified its epoch 1 (so that it has a controller and trajectories)."""
    out = tmp_path_factory.mktemp("run")
    res = train("pendulum", "quick", seed=0, out=out, plots=False, overrides=SMALL)
    for rel in FILES:
        if not (res.path / rel).is_file():
            pytest.skip(f"the run wrote no {rel} with this seed")
    return res.path


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "garbled":
        mid = len(data) // 2
        path.write_bytes(data[:mid] + bytes(b ^ 0x5A for b in data[mid:mid + 8]) + data[mid + 8:])
    elif how == "deleted":
        path.unlink()
    elif how == "emptied":
        path.write_bytes(b"")


def test_an_intact_run_resumes(finished_run, tmp_path):
    d = _copy(finished_run, tmp_path / "d")
    assert train(resume=d, plots=False).summary["real_episodes"] == 5


@pytest.mark.parametrize("how", ["truncated", "garbled", "deleted", "emptied"])
@pytest.mark.parametrize("rel", FILES)
def test_a_damaged_file_is_named_and_never_used(finished_run, tmp_path, rel, how):
    d = _copy(finished_run, tmp_path / "d")
    _damage(d / rel, how)
    name = Path(rel).name
    if how == "deleted" and rel == "config.json":
        pytest.skip("a directory without config.json is not a run directory (its own ConfigError, tested below)")
    with pytest.raises(RunDirectoryError, match=name.replace(".", r"\.")):
        train(resume=d, plots=False)


def test_a_deleted_manifest_and_config_are_named(finished_run, tmp_path):
    d = _copy(finished_run, tmp_path / "d")
    (d / "checkpoint" / "manifest.json").unlink()
    with pytest.raises(RunDirectoryError, match=r"manifest\.json is missing"):
        train(resume=d, plots=False)
    d2 = _copy(finished_run, tmp_path / "d2")
    (d2 / "config.json").unlink()
    with pytest.raises(Exception, match=r"not a velm run directory \(no config\.json\)"):
        train(resume=d2, plots=False)


def test_rows_after_the_checkpoint_are_dropped_but_committed_rows_are_checked(finished_run, tmp_path):
    d = _copy(finished_run, tmp_path / "d")
    before = (d / "metrics.csv").read_bytes()
    with open(d / "metrics.csv", "ab") as f:             # a row written after the checkpoint, cut by a kill
        f.write(b"5,1,shielded,12.5,0,0,20,0,0.0,0,50")
    res = train(resume=d, plots=False)
    assert (d / "metrics.csv").read_bytes() == before and len(res.metrics) == 5
    events = [json.loads(x) for x in (d / "events.jsonl").read_text().splitlines()]
    assert [e["dropped_metrics_rows"] for e in events if e["event"] == "resume"] == [1]
    header = before.split(b"\n", 1)
    (d / "metrics.csv").write_bytes(header[0].replace(b"return", b"reward") + b"\n" + header[1])
    with pytest.raises(RunDirectoryError, match=r"metrics\.csv is edited or corrupt"):
        train(resume=d, plots=False)


def test_a_commit_interrupted_after_its_manifest_is_completed(finished_run, tmp_path):
    """Killed after the manifest was written but before the new files were renamed into place."""
    d = _copy(finished_run, tmp_path / "d")
    for rel in ("checkpoint/state.json", "checkpoint/data.npz"):
        final = d / rel
        shutil.copy(final, d / manifest.pending_name(rel))
        final.write_bytes(b"the previous checkpoint's file")
    assert train(resume=d, plots=False).summary["real_episodes"] == 5
    assert not (d / manifest.pending_name("checkpoint/state.json")).exists()


def test_a_latest_controller_must_be_one_of_the_epochs(finished_run, tmp_path):
    d = _copy(finished_run, tmp_path / "d")
    text = (d / "controllers" / "latest.json").read_text()
    (d / "controllers" / "latest.json").write_text(text.replace("0", "1", 1))   # still JSON, but not the file
    with pytest.raises(RunDirectoryError, match=r"latest\.json"):
        train(resume=d, plots=False)


def test_the_cli_names_a_corrupt_file_without_a_traceback(finished_run, tmp_path):
    from velm.cli import app

    d = _copy(finished_run, tmp_path / "d")
    _damage(d / "checkpoint" / "replay.pkl", "garbled")
    res = CliRunner().invoke(app, ["train", "--resume", str(d)])
    assert res.exit_code == 2 and "replay.pkl is corrupt" in res.output and "Traceback" not in res.output
    _damage(d / "config.json", "truncated")
    res = CliRunner().invoke(app, ["train", "--resume", str(d)])
    assert res.exit_code == 2 and "config.json is truncated" in res.output and "Traceback" not in res.output


# ---------------------------------------------------------------------------------------------- unusable --out
def test_out_that_is_a_file_or_read_only_is_a_clear_error(tmp_path):
    import os

    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(RunDirectoryError, match="is a file, not a directory"):
        RunDir.create(f, "run")
    with pytest.raises(RunDirectoryError, match="cannot create the directory"):
        RunDir.create(f / "below", "run")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):       # root ignores permissions: a read-only bind is not available here
            pytest.skip("running as a user that can write a mode 0500 directory")
        with pytest.raises(RunDirectoryError, match="not writable"):
            RunDir.create(ro, "run")
    finally:
        ro.chmod(0o700)


def test_the_cli_reports_an_unusable_out(tmp_path):
    from velm.cli import app

    f = tmp_path / "file"
    f.write_text("x")
    res = CliRunner().invoke(app, ["train", "pendulum", "--out", str(f), "--set", "real_episodes=1",
                                   "--set", "random_episodes=1"])
    text = " ".join(res.output.split())
    assert res.exit_code == 2 and "is a file, not a directory" in text and "Traceback" not in res.output


def _full_disk_after(monkeypatch, writes: int) -> None:
    """Every file write after the first ``writes`` fails with ENOSPC (what a full file system does)."""
    import velm.train.manifest as man
    import velm.train.rundir as rundir

    count = {"n": 0}

    def failing(real):
        def write(path, data, *a, **k):
            count["n"] += 1
            if count["n"] > writes:
                raise rundir._write_error(Path(path), OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
            return real(path, data, *a, **k)
        return write

    import os

    monkeypatch.setattr(rundir, "atomic_write", failing(rundir.atomic_write))
    monkeypatch.setattr(rundir, "_append_line", failing(rundir._append_line))
    monkeypatch.setattr(man, "write_bytes", failing(man.write_bytes))


def test_a_full_file_system_at_creation_leaves_no_run_directory(tmp_path, monkeypatch):
    _full_disk_after(monkeypatch, 1)
    with pytest.raises(RunDirectoryError, match="No space left on device"):
        RunDir.create(tmp_path, "run")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("writes", [3, 9, 17, 25])
def test_a_full_file_system_mid_run_is_a_clear_error_and_the_run_resumes_later(tmp_path, monkeypatch, writes):
    """The disk fills after a few writes: a RunDirectoryError; once space is back the run resumes from its last
    checkpoint and ends with the rows of a run that never saw a full disk."""
    small = {**SMALL, "real_episodes": 4, "random_episodes": 4}
    whole = train("pendulum", "quick", seed=3, out=tmp_path / "whole", plots=False, overrides=small)
    with monkeypatch.context() as m:
        _full_disk_after(m, writes)
        with pytest.raises(RunDirectoryError, match="No space left on device"):
            train("pendulum", "quick", seed=3, out=tmp_path / "full", plots=False, overrides=small)
    dirs = list((tmp_path / "full").iterdir())
    if writes <= 3:            # config.json could not be written: the new directory was removed again
        assert dirs == []
        return
    assert len(dirs) == 1
    resumed = train(resume=dirs[0], plots=False)
    assert resumed.metrics == whole.metrics


# ------------------------------------------------------------------------- a real full or read-only file system
@pytest.fixture
def tiny_fs(tmp_path):
    """A 48 KiB tmpfs (root only; skipped elsewhere), unmounted afterwards."""
    import subprocess

    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _cli(*args: str):
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "velm.cli", *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "300"})


def test_a_full_tmpfs_is_a_clear_error_and_the_run_resumes_once_there_is_room(tiny_fs, tmp_path):
    import subprocess

    sets = ["--set", "card.horizon=40", "--set", "real_episodes=12", "--set", "random_episodes=12"]
    whole = _cli("train", "pendulum", "--seed", "4", "--out", str(tmp_path / "whole"), *sets)
    assert whole.returncode == 0, whole.stderr
    full = _cli("train", "pendulum", "--seed", "4", "--out", str(tiny_fs), *sets)
    assert full.returncode == 2 and "No space left on device" in full.stdout, full.stdout + full.stderr
    assert "Traceback" not in full.stdout + full.stderr
    dirs = list(tiny_fs.iterdir())
    subprocess.run(["mount", "-o", "remount,size=8m", str(tiny_fs)], check=True)
    if not dirs:     # the disk was full before config.json: nothing was left
        return
    resumed = _cli("train", "--resume", str(dirs[0]))
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    reference = next((tmp_path / "whole").iterdir())
    assert (dirs[0] / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


def test_a_read_only_file_system_is_a_clear_error(tiny_fs):
    import subprocess

    subprocess.run(["mount", "-o", "remount,ro", str(tiny_fs)], check=True)
    res = _cli("train", "pendulum", "--out", str(tiny_fs / "runs"), "--set", "real_episodes=1",
               "--set", "random_episodes=1")
    assert res.returncode == 2 and "Read-only file system" in res.stdout, res.stdout + res.stderr
    res = _cli("train", "pendulum", "--out", str(tiny_fs), "--set", "real_episodes=1", "--set", "random_episodes=1")
    assert res.returncode == 2 and "not writable" in res.stdout, res.stdout + res.stderr


def test_rows_of_a_run_written_by_an_older_velm_follow_its_header(tmp_path, caplog):
    """A resumed run whose epochs.csv predates a column (here ``looped``) gets rows in its own column order:
    nothing shifts under the old header, and the column it lacks is named in a warning."""
    from velm.train.rundir import EPOCH_COLUMNS
    rd = RunDir.create_at(tmp_path / "old")
    old = [c for c in EPOCH_COLUMNS if c != "looped"]
    (rd.path / "epochs.csv").write_text(",".join(old) + "\n")
    fresh = RunDir(rd.path)                      # as a resume opens it
    with caplog.at_level("WARNING"):
        fresh.append_epoch({"epoch": 1, "tubes": 2, "looped": 1, "network_share": 0.75, "note": "x"})
        fresh.append_epoch({"epoch": 2, "tubes": 1, "looped": 0, "network_share": 0.5})
    rows = fresh.rows("epochs.csv")
    assert list(rows[0]) == old
    assert [(r["epoch"], r["tubes"], r["network_share"]) for r in rows] == [("1", "2", "0.75"), ("2", "1", "0.5")]
    assert rows[0]["note"] == "x"
    assert sum("looped" in m for m in caplog.messages) == 1
    # a file with the current header gets every column
    new = RunDir.create_at(tmp_path / "new")
    new.append_epoch({"epoch": 1, "looped": 1})
    assert new.rows("epochs.csv")[0]["looped"] == "1"
