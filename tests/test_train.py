"""Algorithm 1 end to end on a tiny budget: files, safety, resume after SIGKILL, determinism."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from train_faults_tools import killed_at_episode

from velm.errors import ConfigError
from velm.train import TrainConfig, apply_overrides, preset, train

# a tiny but real run: pendulum with a 40-step horizon, 4 random episodes, then shielded episodes
TINY = {
    "card.horizon": 40,
    "real_episodes": 7,
    "episodes_per_epoch": 3,
    "max_epochs": 3,
    "verify_retries": 1,
    "sac.steps_per_epoch": 400,
    "polish.iterations": 20, "polish.eval_every": 10,
    "sac.eval_every": 200,
    "sac.learning_starts": 100,
    "sac.eval_episodes": 1,
    "sac.batch_size": 64,
    "sac.net_arch": "32,32",
    "distill.max_iters": 15,
    "distill.rollouts": 20,
}


def _rows(path: Path, name: str) -> list[dict]:
    with open(path / name, newline="") as f:
        return list(csv.DictReader(f))


def _check_consistent(run_dir: Path, budget: int) -> list[dict]:
    metrics = _rows(run_dir, "metrics.csv")
    assert [int(m["episode"]) for m in metrics] == list(range(len(metrics)))  # no row lost or duplicated
    cum = 0
    for m in metrics:
        cum += int(m["unsafe_steps"])
        assert int(m["cumulative_unsafe_steps"]) == cum
        assert int(m["steps"]) == 40
        assert 0 <= int(m["interventions"]) <= int(m["steps"])
    assert len(metrics) <= budget
    epochs = _rows(run_dir, "epochs.csv")
    assert [int(e["epoch"]) for e in epochs] == list(range(len(epochs)))
    return metrics


def test_end_to_end_tiny_run(tmp_path):
    result = train("pendulum", "quick", seed=0, out=tmp_path, **TINY)
    d = result.path
    for f in ("config.json", "metrics.csv", "epochs.csv", "events.jsonl", "summary.json", "plots/curves.png",
              "models/model_0.json", "checkpoint/state.json"):
        assert (d / f).exists(), f
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["config"]["seed"] == 0 and "torch" in cfg["versions"] and cfg["card"]["horizon"] == 40
    metrics = _check_consistent(d, 7)
    assert [m["phase"] for m in metrics[:4]] == ["random"] * 4
    shielded = [m for m in metrics if m["phase"] == "shielded"]
    epochs = _rows(d, "epochs.csv")
    verified = [e for e in epochs if e["verification"] == "verified"]
    # honest accounting: shielded episodes happen only in epochs whose controller was verified (or reused)
    if not verified:
        assert not shielded
    for m in shielded:
        assert int(m["unsafe_steps"]) == 0  # Lemma 1 on the real (deterministic) pendulum
    for e in {int(m["epoch"]) for m in shielded}:  # one verified-set plot per shielded epoch
        assert (d / "plots" / f"boxes_epoch_{e}.png").is_file()
    if shielded:
        assert (d / "plots" / "boxes.png").is_file()
        assert m["interventions"] != ""  # counted, possibly zero
    for e in epochs[1:]:
        assert float(e["model_seconds"]) >= 0 and float(e["network_seconds"]) > 0
        assert 0 < float(e["theorem1_bound"]) <= 1
    assert result.summary["real_episodes"] == len(metrics)
    # every event line is JSON; each epoch after the random one polished its network (kept or not)
    events = [json.loads(line) for line in (d / "events.jsonl").read_text().splitlines()]
    polished = [e for e in events if e["event"] == "polish"]
    assert polished and all(e["iterations"] == cfg["config"]["polish"]["iterations"] for e in polished)
    assert all(e["return_after"] >= e["return_before"] for e in polished)


def test_same_seed_gives_same_metrics(tmp_path):
    small = {**TINY, "real_episodes": 5, "max_epochs": 1}
    a = train("pendulum", "quick", seed=3, out=tmp_path / "a", plots=False, **small)
    b = train("pendulum", "quick", seed=3, out=tmp_path / "b", plots=False, **small)
    cols = ["episode", "epoch", "phase", "return", "unsafe_steps", "interventions", "model_outside"]
    ra = [[m[c] for c in cols] for m in a.metrics]
    rb = [[m[c] for c in cols] for m in b.metrics]
    assert ra == rb


def test_resume_after_sigkill(tmp_path):
    out = tmp_path / "runs"
    args = [sys.executable, "-m", "velm.cli", "train", "pendulum", "--out", str(out), "--seed", "1"]
    for k, v in TINY.items():
        args += ["--set", f"{k}={v}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 240
    run_dir = None
    try:
        # kill it once epoch 0 is checkpointed and the run is inside epoch 1 (model learning / SAC / shield)
        while time.time() < deadline:
            dirs = list(out.glob("pendulum-velm-s1-*"))
            if dirs and (dirs[0] / "checkpoint" / "state.json").exists():
                run_dir = dirs[0]
                state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
                if state["epoch"] >= 1:
                    time.sleep(1.0)
                    break
            if proc.poll() is not None:
                break
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert run_dir is not None, "the run never wrote its first checkpoint"
    before = _rows(run_dir, "metrics.csv")
    events_before = [json.loads(x)["event"] for x in (run_dir / "events.jsonl").read_text().splitlines()]
    assert "finished" not in events_before, "the run finished before it could be killed: make it longer"
    result = train(resume=run_dir)
    metrics = _check_consistent(run_dir, 7)
    assert len(metrics) >= len(before) >= 4
    assert [m["phase"] for m in metrics[:4]] == ["random"] * 4
    assert result.summary["real_episodes"] == len(metrics)
    events = [json.loads(x)["event"] for x in (run_dir / "events.jsonl").read_text().splitlines()]
    assert "resume" in events and events[-1] == "finished"
    # resuming a finished run changes nothing
    train(resume=run_dir)
    assert _rows(run_dir, "metrics.csv") == metrics


def test_early_stopping_waits_for_patience_evaluations_without_improvement():
    from velm.train.agent import EarlyStopping

    stop = EarlyStopping(patience=2)
    assert [stop.update(v) for v in (-50.0, -40.0, -30.0, -30.0, -20.0)] == [False] * 5
    assert stop.best == -20.0
    assert stop.update(-25.0) is False and stop.update(-21.0) is True
    nan = EarlyStopping(patience=1)
    assert nan.update(float("nan")) is True


def test_config_overrides_and_errors():
    cfg = apply_overrides(preset("cartpole", "paper"), {"sac.learning_rate": "5e-4", "real_episodes": "30",
                                                        "feed_real_to_sac": "true", "sac.net_arch": "16,16"})
    assert cfg.sac.learning_rate == 5e-4 and cfg.real_episodes == 30 and cfg.feed_real_to_sac
    assert cfg.sac.net_arch == (16, 16)
    assert preset("cartpole", "paper").sac.learning_rate == 1e-4  # the artifact's cartpole setting
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown key"):
        apply_overrides(cfg, {"sac.learnin_rate": "1"})
    with pytest.raises(ConfigError, match="sac.learning_rate: expected a number"):
        apply_overrides(cfg, {"sac.learning_rate": "fast"})
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("pendulum", "huge")
    with pytest.raises(ConfigError, match="use the benchmark argument, --preset, --method and --seed"):
        apply_overrides(cfg, {"method": "ppo"})
    with pytest.raises(ConfigError, match="unknown method 'ppo'; methods: velm, sac"):
        TrainConfig(method="ppo")


def test_every_section_is_typed_and_checked_when_parsed():
    from velm.control import DistillConfig
    from velm.model.config import LearnConfig
    from velm.reach.options import ReachOptions
    from velm.train.config import CardOverrides

    cfg = preset("pendulum")
    assert isinstance(cfg.distill, DistillConfig) and isinstance(cfg.model, LearnConfig)
    assert isinstance(cfg.card, CardOverrides) and cfg.distill.reach == ReachOptions()
    assert cfg.distill.max_iters == 10                       # the quick preset's distillation budget
    assert preset("cartpole").distill.directions == 10        # and the artifact's per-benchmark settings
    new = apply_overrides(cfg, {"distill.reach.order": "5", "max_order": 6, "model.sparse.degree": "3",
                                "model.beta": 0.1, "card.horizon": "40", "card.initial.theta": "-0.1,0.1",
                                "distill.anchor_r": "0.1,1", "distill.directions": 6, "distill.top_b": 5})
    assert new.distill.reach.order == 5 and new.model.sparse.degree == 3 and new.model.beta == 0.1
    assert new.card.horizon == 40 and new.card.initial == {"theta": (-0.1, 0.1)}
    assert new.distill.anchor_r == (0.1, 1.0) and (new.distill.directions, new.distill.top_b) == (6, 5)
    assert TrainConfig.from_dict(json.loads(json.dumps(new.to_dict()))) == new   # config.json reads back
    cases = {
        "distill.max_itres": ("5", "unknown key 'distill.max_itres'; distill keys: .*max_iters.*reach.<key>"),
        "distill.reach.ordr": ("5", "unknown key 'distill.reach.ordr'; distill.reach keys: cutoff, divergence"),
        "model.sparse.degre": ("2", "unknown key 'model.sparse.degre'; model.sparse keys: degree"),
        "card.horizn": ("2", "unknown key 'card.horizn'; card keys: constants.<key>, dt, horizon"),
        "orderr": ("4", "unknown key 'orderr'; keys: .*real_episodes"),
        "distill.max_iters": ("ten", "distill.max_iters: expected an integer, got 'ten'"),
        "distill.model_noise": ("perhaps", "distill.model_noise: expected true/false"),
        "distill.reach.order": ("0", "distill.reach: reach option order must be in"),
        "model.beta": ("2", "model: beta must be in"),
        "card.initial.theta": ("1", "card.initial.theta: expected 2 comma-separated numbers"),
        "distill.seed": ("3", "distill.seed is set per epoch"),
        "torch_threads": ("0", "torch_threads must be at least 1"),
        "sac": ("1", "sac is a section: set sac.<key>"),
        "real_episodes.x": ("1", "real_episodes is not a section"),
    }
    for key, (value, message) in cases.items():
        with pytest.raises(ConfigError, match=message):
            apply_overrides(cfg, {key: value})
    with pytest.raises(ConfigError, match="distill.max_iters: expected an integer, got 2.5"):
        apply_overrides(cfg, {"distill.max_iters": 2.5})       # Python values are checked too
    with pytest.raises(ConfigError, match="unknown key 'order'"):
        TrainConfig.from_dict({**cfg.to_dict(), "order": 4})    # saved configs are read with the same checks


def test_a_misspelt_key_fails_before_anything_runs(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import velm.train.context as context
    from velm.cli import app

    def no_run(*args, **kwargs):
        raise AssertionError("a run started")

    monkeypatch.setattr(context, "make", no_run)
    with pytest.raises(ConfigError, match="max_iters"):
        train("pendulum", out=tmp_path, **{"distill.max_itres": 5})
    res = CliRunner().invoke(app, ["train", "pendulum", "--out", str(tmp_path), "--set", "distill.max_itres=5"])
    assert res.exit_code == 2 and "unknown key 'distill.max_itres'" in res.output and "max_iters" in res.output
    res = CliRunner().invoke(app, ["train", "pendulum", "--out", str(tmp_path), "--set", "seed=3"])
    assert res.exit_code == 2 and "--seed" in res.output
    assert not any(tmp_path.iterdir())                        # no run directory was created


def test_diverging_sac_baseline_stops_with_a_reason_and_keeps_its_episodes(tmp_path, monkeypatch):
    from stable_baselines3 import SAC
    real_learn = SAC.learn
    calls = {"n": 0}

    def learn_then_nan(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= 2:                     # the first epoch's two episodes (one learn call each)
            return real_learn(self, *args, **kwargs)
        raise ValueError("Expected parameter loc to satisfy the constraint Real(), but found invalid values: nan")

    monkeypatch.setattr(SAC, "learn", learn_then_nan)
    small = {**TINY, "real_episodes": 6, "episodes_per_epoch": 2, "max_epochs": 5}
    res = train("pendulum", "quick", seed=0, method="sac", out=tmp_path, plots=False, **small)
    assert "diverged" in res.summary["stop_reason"]
    assert res.summary["real_episodes"] == 2 and len(res.metrics) == 2
    assert res.epochs[-1]["note"] == "stopped: SAC diverged"
    assert json.loads((res.path / "summary.json").read_text())["stop_reason"] == res.summary["stop_reason"]
    events = [json.loads(line)["event"] for line in (res.path / "events.jsonl").read_text().splitlines()]
    assert "sac_diverged" in events and events[-1] == "finished"


def test_a_crash_between_shielded_episodes_loses_and_repeats_nothing(tmp_path, monkeypatch):
    """Every shielded episode is committed with the checkpoint: a run that dies after the first shielded
    episode of epoch 1 resumes with the second one, and ends with the uninterrupted run's metrics."""
    small = {**TINY, "real_episodes": 6, "max_epochs": 1}
    whole = train("pendulum", "quick", seed=2, out=tmp_path / "whole", plots=False, **small)
    shielded = [m for m in whole.metrics if m["phase"] == "shielded"]
    if len(shielded) < 2:
        pytest.skip("epoch 1 did not verify with this seed: nothing to interrupt")
    with killed_at_episode(monkeypatch, 6):
        train("pendulum", "quick", seed=2, out=tmp_path / "cut", plots=False, **small)
    run_dir = next((tmp_path / "cut").iterdir())
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == 5 and state["exploring"]
    resumed = train(resume=run_dir, plots=False)
    assert resumed.metrics == whole.metrics
    timing = ("model_seconds", "network_seconds", "shield_seconds")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in timing} for r in rows]  # noqa: E731
    assert strip(resumed.epochs) == strip(whole.epochs)
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    assert [e["dropped_metrics_rows"] for e in events if e["event"] == "resume"] == [0]
    assert sum(1 for e in events if e["event"] == "model_learned") == 1   # steps 1-3 were not redone


def test_a_crash_during_sac_training_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    """Killed while SAC trains in epoch 2 (the agent is in the checkpoint of epoch 1): the resumed run redoes
    epoch 2 and ends with the same rows as the run that was never interrupted (every generator is restored)."""
    import velm.train.methods.velm as velm_method

    small = {**TINY, "real_episodes": 8, "episodes_per_epoch": 2, "max_epochs": 2}
    whole = train("pendulum", "quick", seed=0, out=tmp_path / "whole", plots=False, **small)
    if len(whole.epochs) < 3:
        pytest.skip("the run ended before epoch 2")
    real_train = velm_method.train_on_model

    def crash_in_epoch_2(ctx, model, steps):
        if ctx.state.epoch == 2:
            real_train(ctx, model, steps // 2)        # part of the training happens, then the process dies
            raise KeyboardInterrupt("killed")
        return real_train(ctx, model, steps)

    monkeypatch.setattr(velm_method, "train_on_model", crash_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train("pendulum", "quick", seed=0, out=tmp_path / "cut", plots=False, **small)
    monkeypatch.setattr(velm_method, "train_on_model", real_train)
    run_dir = next((tmp_path / "cut").iterdir())
    resumed = train(resume=run_dir, plots=False)
    assert resumed.metrics == whole.metrics


def test_tensorboard_logs_the_safety_scalars_next_to_sacs(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    result = train("pendulum", "quick", seed=0, out=tmp_path / "runs", plots=False,
                   overrides={**TINY, "tensorboard": str(tmp_path / "tb")})
    files = list((tmp_path / "tb" / result.path.name).glob("events.out.tfevents.*"))
    assert len(files) == 1
    acc = EventAccumulator(str(files[0]))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"real/return", "safety/unsafe_steps", "safety/cumulative_unsafe_steps", "safety/interventions",
            "model/eps_max", "verify/theorem1_bound", "verify/verified"} <= tags
    assert any(t.startswith("train/") for t in tags), tags  # SB3's own (losses, entropy coefficient)
    metrics = _rows(result.path, "metrics.csv")
    returns = [e.value for e in acc.Scalars("real/return")]
    assert returns == pytest.approx([float(m["return"]) for m in metrics], rel=1e-6)
    assert result.summary["theorem1_bound"] is not None and 0.0 <= result.summary["theorem1_bound"] <= 1.0


@pytest.mark.parametrize("keep_best", [True, False])
def test_training_ends_with_the_networks_of_its_best_evaluation(monkeypatch, keep_best):
    """The model evaluations are scripted (best at the second of four): with sac.keep_best the agent ends with
    the actor and critics it had at that evaluation, without it with the last ones."""
    from types import SimpleNamespace

    import stable_baselines3.common.evaluation as sb3_eval
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv

    from velm.benchmarks import card, make
    from velm.train import agent as agent_mod

    cfg = apply_overrides(preset("pendulum"), {"sac.keep_best": keep_best, "sac.net_arch": "8,8",
                                               "sac.eval_every": 50, "sac.learning_starts": 10,
                                               "sac.patience": 3, "sac.n_envs": 1})
    events = []
    ctx = SimpleNamespace(cfg=cfg, card=card("pendulum"), state=SimpleNamespace(epoch=1), agent=None, tb=None,
                          rd=SimpleNamespace(event=lambda name, **kw: events.append((name, kw)),
                                             path=None),
                          progress=lambda info: None)
    monkeypatch.setattr(agent_mod, "model_env", lambda ctx, model, n, seed: DummyVecEnv([lambda: make("pendulum")]))
    monkeypatch.setattr(agent_mod, "_attach_logger", lambda ctx, agent: None)
    script, seen = iter([-10.0, -3.0, -7.0, -5.0, -6.0]), []

    def scripted(agent, env, **kw):
        seen.append({k: v.clone() for k, v in agent.policy.state_dict().items()})
        return next(script), 0.0

    monkeypatch.setattr(sb3_eval, "evaluate_policy", scripted)
    agent_mod.train_on_model(ctx, model=None, steps=500)
    assert len(seen) == 5                                # stopped by patience 3 after the best (the second)
    final = ctx.agent.policy.state_dict()
    expected = seen[1] if keep_best else seen[-1]
    assert all(torch.equal(final[k], expected[k]) for k in final)
    assert not all(torch.equal(seen[1][k], seen[-1][k]) for k in final)   # training did change them
    kept = [kw for name, kw in events if name == "sac_best_kept"]
    assert kept == ([{"epoch": 1, "steps": 100, "best": -3.0, "trained": 250}] if keep_best else [])


def test_an_unsafe_network_is_trained_again_and_the_safer_one_kept(monkeypatch):
    """Scripted unsafe shares: 0.5 after the epoch's training, 0.7 after the first retraining (worse: the
    networks before it are put back), 0.2 after the second (kept); then the budget of 2 is spent."""
    from types import SimpleNamespace

    import torch

    from velm.train import agent as agent_mod

    cfg = apply_overrides(preset("pendulum"), {"unsafe_retrain": 2})
    policy = torch.nn.Linear(2, 1)
    events, weights = [], iter([1.0, 2.0])
    ctx = SimpleNamespace(cfg=cfg, state=SimpleNamespace(epoch=1), agent=SimpleNamespace(policy=policy),
                          rd=SimpleNamespace(event=lambda name, **kw: events.append((name, kw))))
    shares = iter([0.5, 0.7, 0.2])
    monkeypatch.setattr(agent_mod, "unsafe_share_on_model", lambda ctx, model, seed: next(shares))
    trained_with = []

    def fake_training(ctx, model, steps):
        trained_with.append(steps)
        w = next(weights)
        with torch.no_grad():
            ctx.agent.policy.weight.fill_(w)
        return 1.5

    monkeypatch.setattr(agent_mod, "train_on_model", fake_training)
    before = policy.weight.detach().clone()
    seconds = agent_mod.train_while_unsafe(ctx, model=None, times=2)
    assert seconds == 3.0 and trained_with == [cfg.sac.steps_per_epoch // 2] * 2
    assert torch.all(policy.weight == 2.0)                 # the second retraining was safer: kept
    assert not torch.all(before == 2.0)
    names = [n for n, _ in events]
    assert names == ["network_unsafe_on_model", "network_safer_before", "network_unsafe_on_model"]
    # a safe network is not trained again
    shares = iter([0.0])
    assert agent_mod.train_while_unsafe(ctx, model=None, times=2) == 0.0 and len(trained_with) == 2


def test_the_unsafe_share_counts_rollouts_that_leave_the_safe_set():
    from types import SimpleNamespace

    from velm.benchmarks import card
    from velm.train import agent as agent_mod

    c = card("pendulum")
    cfg = preset("pendulum")
    model = c.true_model(eps=0.0)
    ctx = SimpleNamespace(cfg=cfg, card=c, model_reward=None)

    def const(u):
        return SimpleNamespace(predict=lambda S, deterministic: (np.full((len(S), 1), u), None))

    ctx.agent = const(0.0)       # upright from a small initial box, no push: falls late, if at all
    hold = agent_mod.unsafe_share_on_model(ctx, model, seed=3)
    ctx.agent = const(1.0)       # full push one way: leaves |theta| <= 0.4
    push = agent_mod.unsafe_share_on_model(ctx, model, seed=3)
    assert push == 1.0 and hold < push
