"""The method registry: a new training method is one module (a Method subclass) over the shared parts."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
from train_faults_tools import killed_at_episode

from velm.errors import ConfigError
from velm.train import methods, train
from velm.train.episodes import random_episodes
from velm.train.methods.base import Method
from velm.train.records import Verification


@dataclass
class CoinState:
    flips: int = 0          # a method-specific counter, checkpointed next to the shared ones


class RandomOnly(Method):
    """A minimal method: random real episodes, two per epoch, no agent (what a new module has to write)."""

    name = "random_only"
    State = CoinState

    def run(self) -> None:
        ctx = self.ctx
        while ctx.budget_left > 0 and ctx.state.epoch < ctx.cfg.max_epochs:
            random_episodes(ctx, min(ctx.cfg.real_episodes, ctx.state.episodes_done + 2), phase="random")
            self.state.flips += 1
            ctx.record_epoch({"verification": Verification.NOT_APPLICABLE, "note": "coin"})
            ctx.state.epoch += 1
            self.checkpoint()


def test_registry_names_and_errors():
    assert methods.names()[:2] == ("velm", "sac")
    assert "velm (shielded, Algorithm 1)" in methods.describe()
    assert methods.get("sac").name == "sac" and methods.get("velm").shielded
    with pytest.raises(ConfigError, match="unknown method 'ppo'; methods: velm, sac"):
        methods.get("ppo")


def test_a_new_method_is_one_class_and_one_registry_line(tmp_path, monkeypatch):
    monkeypatch.setitem(methods._REGISTRY, "random_only", (f"{__name__}:RandomOnly", "random episodes only"))
    res = train("pendulum", method="random_only", out=tmp_path, plots=False,
                overrides={"card.horizon": 20, "real_episodes": 5, "random_episodes": 1})
    assert [int(m["episode"]) for m in res.metrics] == [0, 1, 2, 3, 4]
    assert [int(m["epoch"]) for m in res.metrics] == [0, 0, 1, 1, 2]
    assert [e["verification"] for e in res.epochs] == ["n/a"] * 3
    state = json.loads((res.path / "checkpoint" / "state.json").read_text())
    assert state["flips"] == 3 and state["finished"] and state["episodes_done"] == 5
    assert res.summary["method"] == "random_only" and res.summary["intervention_rate"] is None
    assert json.loads((res.path / "config.json").read_text())["config"]["method"] == "random_only"
    # resuming the finished run restores the method's own state and changes nothing
    again = train(resume=res.path, plots=False)
    assert again.metrics == res.metrics
    with pytest.raises(ConfigError, match="keeps its saved configuration"):
        train(resume=res.path, overrides={"real_episodes": 9})
    with pytest.raises(ConfigError, match="holds a run with benchmark='pendulum'; it cannot be resumed as "
                                          "benchmark='acc'"):
        train("acc", resume=res.path)
    with pytest.raises(ConfigError, match="method='random_only'.*method='sac'"):
        train(resume=res.path, method="sac")
    assert train("pendulum", resume=res.path, seed=0, plots=False).metrics == res.metrics   # agreeing is fine


def test_a_run_killed_before_its_first_checkpoint_restarts_without_duplicate_rows(tmp_path, monkeypatch):
    monkeypatch.setitem(methods._REGISTRY, "random_only", (f"{__name__}:RandomOnly", "random episodes only"))
    small = {"card.horizon": 20, "real_episodes": 4, "random_episodes": 1}
    res = train("pendulum", method="random_only", out=tmp_path, plots=False, overrides=small)
    for f in (res.path / "checkpoint").iterdir():      # as if killed after its rows but before any checkpoint
        f.unlink()
    again = train(resume=res.path, plots=False)
    assert [int(m["episode"]) for m in again.metrics] == [0, 1, 2, 3]
    assert again.metrics == res.metrics                 # redone from scratch, deterministically


def test_the_random_phase_commits_every_episode(tmp_path, monkeypatch):
    """A crash after two random episodes keeps both (checkpointed), and the resumed run's random episodes equal
    an uninterrupted run's."""
    from velm.train.methods.velm import Velm

    def stop(self):                                    # no model/SAC/shield work: the random phase is the subject
        self.ctx.state.epoch = self.ctx.cfg.max_epochs + 1

    monkeypatch.setattr(Velm, "epoch", stop)
    small = {"card.horizon": 20, "real_episodes": 6, "random_episodes": 4}
    whole = train("pendulum", out=tmp_path / "whole", plots=False, overrides=small)

    with killed_at_episode(monkeypatch, 3):
        train("pendulum", out=tmp_path / "cut", plots=False, overrides=small)
    run_dir = next((tmp_path / "cut").iterdir())
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == 2
    resumed = train(resume=run_dir, plots=False)
    assert resumed.metrics == whole.metrics and len(resumed.metrics) == 4
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    assert [e["dropped_metrics_rows"] for e in events if e["event"] == "resume"] == [0]


def test_one_writer_per_run_directory_and_per_experiment(tmp_path, monkeypatch):
    from velm.experiments import run as run_grid
    from velm.train.lock import DirectoryLock

    monkeypatch.setitem(methods._REGISTRY, "random_only", (f"{__name__}:RandomOnly", "random episodes only"))
    res = train("pendulum", method="random_only", out=tmp_path, plots=False,
                overrides={"card.horizon": 20, "real_episodes": 2, "random_episodes": 1})
    with DirectoryLock(res.path, "run directory"):     # another process is writing it
        with pytest.raises(ConfigError, match=r"run directory .* is being written by another velm process \(pid"):
            train(resume=res.path, plots=False)
    assert train(resume=res.path, plots=False).metrics == res.metrics   # free again once released
    grid = {"name": "g", "benchmarks": ["pendulum"], "seeds": [0], "methods": ["sac"],
            "overrides": {"card.horizon": 20, "real_episodes": 4}}
    root = tmp_path / "exp" / "g"
    root.mkdir(parents=True)
    with DirectoryLock(root, "experiment directory"):
        with pytest.raises(ConfigError, match="experiment directory .* is being written"):
            run_grid(grid, tmp_path / "exp", workers=1)
    with pytest.raises(ConfigError, match="workers: expected a positive integer"):
        run_grid(grid, tmp_path / "exp", workers=0)


def test_run_names_cannot_leave_the_output_directory(tmp_path):
    from velm.train.rundir import RunDir

    for label in ("../escaped", "a/b", "..", "/abs"):
        rd = RunDir.create(tmp_path / "out", label)
        assert rd.path.parent == tmp_path / "out" and rd.path.name.startswith(("_", "a_b", "run"))
