"""The method registry: a new training method is one module (a Method subclass) over the shared parts."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest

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
    assert methods.names() == ("velm", "sac")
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
