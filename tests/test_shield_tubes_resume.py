"""A run keeps its tubes across epochs and across a resume: the checkpoint names the epochs whose controllers
are the shield's tubes, a resumed run loads them from controllers/epoch_<e>.json and re-checks them (one batched
call) against the current model before it explores with them."""

from __future__ import annotations

import csv
import json

import pytest
from test_train import TINY
from train_faults_tools import killed_at_episode

from velm.train import train

SMALL = {**TINY, "real_episodes": 8, "episodes_per_epoch": 2, "max_epochs": 2}


def _events(run_dir):
    return [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines() if x.strip()]


def test_resume_keeps_the_tubes(tmp_path, monkeypatch):
    # record_episode calls: 4 random episodes, 2 of epoch 1, then the second of epoch 2 is "killed"
    with killed_at_episode(monkeypatch, 8):
        train("pendulum", "quick", seed=0, out=tmp_path, plots=False, **SMALL)
    run_dir = next(tmp_path.iterdir())
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    if not state["exploring"] or state["epoch"] != 2:
        pytest.skip("epoch 2 explored nothing with this seed: nothing to resume with tubes")
    tubes = state["tube_epochs"]
    assert tubes == [2, 1]       # this seed verifies both epochs on one model: two tubes, the newest first
    assert all((run_dir / "controllers" / f"epoch_{e}.json").is_file() for e in tubes)
    assert json.loads((run_dir / "controllers" / "tubes_epoch_2.json").read_text())["epochs"] == tubes
    result = train(resume=run_dir, plots=False)
    rechecks = [e for e in _events(run_dir) if e["event"] == "tubes_rechecked" and e["why"] == "resume"]
    assert [e["kept"] for e in rechecks] == [tubes] and rechecks[0]["reach_calls"] >= 1
    with open(run_dir / "epochs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[2]["tubes"]) == len(tubes) and 0 <= int(rows[2]["looped"]) <= len(tubes)
    assert 0.0 <= float(rows[2]["network_share"]) <= 1.0
    shielded = [m for m in result.metrics if m["phase"] == "shielded" and int(m["epoch"]) == 2]
    assert len(shielded) == 2 and all(int(m["unsafe_steps"]) == 0 for m in shielded)
    # the finished run's checkpoint still names its tubes
    assert json.loads((run_dir / "checkpoint" / "state.json").read_text())["tube_epochs"] == tubes
