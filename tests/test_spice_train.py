"""``--method spice`` in the shared harness: the same run files as velm's, resume after a kill, determinism."""

from __future__ import annotations

import json
import re

import pytest
from train_faults_tools import events_of, killed_at_episode, sigkill_then_resume

from velm.train import methods, train
from velm.train.rundir import EPOCH_COLUMNS, METRICS_COLUMNS

TINY = {"card.horizon": 20, "real_episodes": 5, "random_episodes": 2, "episodes_per_epoch": 2, "max_epochs": 3,
        "sac.steps_per_epoch": 200, "sac.eval_every": 200, "sac.learning_starts": 50, "sac.eval_episodes": 1,
        "sac.batch_size": 32, "sac.net_arch": "16,16", "sac.buffer_size": 2000, "spice.model_episodes_per_real": 2}
TIMING = ("model_seconds", "network_seconds", "shield_seconds")


def _strip(rows):
    """epochs rows without their wall-clock parts (the seconds columns, the shield's us/step in the note)."""
    return [{k: re.sub(r"\d+ us/step", "_ us/step", v) for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    return train("pendulum", "quick", seed=0, method="spice", out=tmp_path_factory.mktemp("whole"), plots=False,
                 **TINY)


def test_spice_is_registered_and_shielded():
    assert "spice" in methods.names() and methods.get("spice").shielded


def test_a_spice_run_writes_the_files_of_a_velm_run(whole):
    d = whole.path
    for rel in ("config.json", "metrics.csv", "epochs.csv", "summary.json", "events.jsonl", "checkpoint/state.json",
                "checkpoint/data.npz", "checkpoint/sac.zip", "checkpoint/replay.pkl", "checkpoint/manifest.json",
                "models/model_0.json", "models/model_1.json"):
        assert (d / rel).is_file(), rel
    assert (d / "metrics.csv").read_text().splitlines()[0] == ",".join(METRICS_COLUMNS)
    assert (d / "epochs.csv").read_text().splitlines()[0] == ",".join(EPOCH_COLUMNS)
    assert [m["phase"] for m in whole.metrics] == ["random"] * 2 + ["shielded"] * 3     # real episodes only
    assert [int(e["epoch"]) for e in whole.epochs] == [0, 1, 2]
    for e in whole.epochs[1:]:
        assert float(e["model_seconds"]) > 0 and float(e["network_seconds"]) > 0 and float(e["shield_seconds"]) > 0
        assert "us/step" in e["note"] and float(e["eps_max"]) > 0
    s = whole.summary
    assert s["method"] == "spice" and s["real_episodes"] == 5 and s["intervention_rate"] is not None
    assert s["shield_seconds"] == pytest.approx(sum(float(e["shield_seconds"] or 0) for e in whole.epochs))
    events = [json.loads(x) for x in (d / "events.jsonl").read_text().splitlines()]
    stats = [e for e in events if e["event"] == "shield_stats"]
    assert len(stats) == 2 and all(e["mean_step_us"] > 0 and e["steps"] == 20 * (2, 1)[i] for i, e in enumerate(stats))
    interventions = sum(int(m["interventions"]) for m in whole.metrics)
    assert interventions == sum(e["interventions"] for e in stats)


def test_spice_is_deterministic_by_seed_and_resumes_after_a_kill(whole, tmp_path, monkeypatch):
    again = train("pendulum", "quick", seed=0, method="spice", out=tmp_path / "again", plots=False, **TINY)
    assert again.metrics == whole.metrics and _strip(again.epochs) == _strip(whole.epochs)
    with killed_at_episode(monkeypatch, 4):          # the second shielded episode of epoch 1 is lost
        train("pendulum", "quick", seed=0, method="spice", out=tmp_path / "cut", plots=False, **TINY)
    run_dir = next((tmp_path / "cut").iterdir())
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == 3 and state["exploring"] and state["shield_stats"]["steps"] == 20
    resumed = train(resume=run_dir, plots=False)
    assert resumed.metrics == whole.metrics
    assert _strip(resumed.epochs) == _strip(whole.epochs)
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    assert sum(1 for e in events if e["event"] == "model_learned") == 2     # epoch 1's model was not refitted


def test_sigkill_of_the_command_resumes_to_the_uninterrupted_run(whole, tmp_path):
    """A real SIGKILL of ``velm train --method spice`` once it has played a shielded episode, then ``--resume``:
    the same real-episode rows as the run that was never killed."""
    run_dir = sigkill_then_resume("pendulum", "spice", 0, TINY, tmp_path / "cut")
    assert (run_dir / "metrics.csv").read_bytes() == (whole.path / "metrics.csv").read_bytes()
    events = events_of(run_dir)
    assert "resume" in events and "finished" in events
