"""Bring your own environment: velm.train(env, problem=...) and velm train --env SPEC --problem FILE on a tiny
budget; the model and the reward are learned from the environment's transitions; resume from the saved SPEC;
the errors a user meets first."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

import velm
from velm.benchmarks import load_card
from velm.cli import app
from velm.errors import ConfigError, ModelError
from velm.model import LearnedModelEnv, SymbolicModel
from velm.model.reward import LearnedReward
from velm.train.userenv import resolve_env

ROOT = Path(__file__).resolve().parents[1]
PENDULUM_SPEC = f"{ROOT / 'examples' / 'gym_envs.py'}:pendulum"
PENDULUM_CARD = str(ROOT / "examples" / "gym_pendulum.yaml")
CAR_CARD = str(ROOT / "examples" / "gym_mountaincar.yaml")

# 4 random episodes of 40 steps, then one epoch: model + reward learned, a little SAC, a short distillation
TINY = {
    "card.horizon": 40, "real_episodes": 6, "episodes_per_epoch": 2, "max_epochs": 1, "verify_retries": 0,
    "sac.steps_per_epoch": 300, "sac.eval_every": 150, "sac.learning_starts": 100, "sac.eval_episodes": 1,
    "polish.iterations": 20, "polish.eval_every": 10,
    "sac.batch_size": 64, "sac.net_arch": "16,16", "distill.max_iters": 2,
    "distill.rollouts": 10,
}


def _rows(path: Path, name: str) -> list[dict]:
    with open(path / name, newline="") as f:
        return list(csv.DictReader(f))


class _RewardLog(gym.Wrapper):
    """Records the environment's own rewards, one list per episode."""

    def __init__(self, env):
        super().__init__(env)
        self.episodes: list[list[float]] = []

    def reset(self, **kw):
        self.episodes.append([])
        return self.env.reset(**kw)

    def step(self, a):
        out = self.env.step(a)
        self.episodes[-1].append(float(out[1]))
        return out


def test_train_a_gymnasium_env_from_python(tmp_path):
    logged = _RewardLog(resolve_env(PENDULUM_SPEC))
    result = velm.train(lambda: logged, problem=PENDULUM_CARD, out=tmp_path, plots=False, **TINY)
    d = result.path
    assert d.name.startswith("gym_pendulum-velm-s0-")
    for f in ("config.json", "metrics.csv", "epochs.csv", "events.jsonl", "summary.json", "checkpoint/state.json",
              "models/model_0.json", "models/reward_0.json"):
        assert (d / f).is_file(), f
    saved = json.loads((d / "config.json").read_text())
    assert saved["config"]["env"] == "" and "dynamics" not in saved["card"]
    # the metrics are the real environment's: its own reward (reward: env), its steps, nothing else stepped it
    metrics = _rows(d, "metrics.csv")
    assert len(metrics) == len(logged.episodes) >= 4
    for m, rewards in zip(metrics, logged.episodes):
        assert int(m["steps"]) == len(rewards) == 40
        assert float(m["return"]) == pytest.approx(sum(rewards), rel=1e-9, abs=1e-9)
    # the model and the reward were learned from those transitions
    model = SymbolicModel.from_json((d / "models" / "model_0.json").read_text())
    assert model.meta["learned_from"] == "160 real transitions" and model.meta["n_input"] == 160
    assert np.all(model.eps >= np.finfo(np.float32).eps)   # float32 observations: eps covers their rounding
    reward = LearnedReward.from_dict(json.loads((d / "models" / "reward_0.json").read_text()))
    assert reward.meta["nrmse_holdout"] < 0.5
    events = [json.loads(x) for x in (d / "events.jsonl").read_text().splitlines()]
    assert events[0]["env"].endswith("(factory)")
    assert any(e["event"] == "model_learned" and "reward" in e for e in events)
    # an environment given as an object must be given again to resume
    with pytest.raises(ConfigError, match="pass it again"):
        velm.train(resume=d)
    again = velm.train(lambda: logged, resume=d, plots=False)
    assert again.metrics == result.metrics


def test_cli_run_killed_and_resumed_from_its_saved_spec(tmp_path):
    out = tmp_path / "runs"
    args = [sys.executable, "-m", "velm.cli", "train", "--env", PENDULUM_SPEC, "--problem", PENDULUM_CARD,
            "--out", str(out)] + [x for k, v in TINY.items() for x in ("--set", f"{k}={v}")]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    run_dir, deadline = None, time.time() + 120
    try:   # kill it once epoch 0 is committed, inside epoch 1
        while time.time() < deadline and proc.poll() is None:
            state = next(out.glob("gym_pendulum-velm-s0-*/checkpoint/state.json"), None)
            if state is not None and json.loads(state.read_text())["epoch"] >= 1:
                run_dir = state.parents[1]
                break
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate()
    assert run_dir is not None, f"the run never committed epoch 0: {err.decode()[-2000:]}"
    assert json.loads((run_dir / "config.json").read_text())["config"]["env"] == PENDULUM_SPEC
    res = CliRunner().invoke(app, ["train", "--resume", str(run_dir)])
    assert res.exit_code == 0, res.output
    metrics = _rows(run_dir, "metrics.csv")
    assert [int(m["episode"]) for m in metrics] == list(range(len(metrics))) and len(metrics) >= 4
    assert [m["phase"] for m in metrics[:4]] == ["random"] * 4
    events = [json.loads(x)["event"] for x in (run_dir / "events.jsonl").read_text().splitlines()]
    assert "resume" in events and events[-1] == "finished"
    res = CliRunner().invoke(app, ["train", "--resume", str(run_dir), "--env", "MountainCarContinuous-v0"])
    assert res.exit_code == 2 and "cannot be resumed on" in res.output


def test_cli_sac_baseline_on_a_registered_gymnasium_id(tmp_path):
    res = CliRunner().invoke(app, ["train", "--env", "MountainCarContinuous-v0", "--problem", CAR_CARD, "--method",
                                   "sac", "--out", str(tmp_path), "--set", "real_episodes=4", "--set",
                                   "card.horizon=20", "--set", "episodes_per_epoch=2"])
    assert res.exit_code == 0, res.output
    (d,) = tmp_path.glob("gym_mountaincar-sac-s0-*")
    metrics = _rows(d, "metrics.csv")
    assert [m["phase"] for m in metrics] == ["sac"] * 4 and all(int(m["steps"]) == 20 for m in metrics)
    assert json.loads((d / "config.json").read_text())["config"]["env"] == "MountainCarContinuous-v0"


def _write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "user_envs.py"
    p.write_text(text)
    return str(p)


def test_bad_specs_are_errors_that_say_what_to_fix(tmp_path):
    f = _write(tmp_path, "import gymnasium as gym\n"
                         "def not_an_env():\n    return 42\n"
                         "def broken():\n    raise RuntimeError('no simulator licence')\n"
                         "value = 3\n")
    cases = [
        ("Pendulum", "not a registered Gymnasium id"),
        ("no_such_pkg_xyz.envs:make", "no module 'no_such_pkg_xyz.envs'"),
        (f"{tmp_path}/missing.py:make", "no file"),
        (f"{f}:make", "has no function 'make'"),
        (f"{f}:value", "is not a function"),
        (f"{f}:not_an_env", "returned a int, not a gymnasium.Env"),
        (f"{f}:broken", "RuntimeError: no simulator licence"),
        (f"{f}:", "expected package.module:function"),
    ]
    for spec, fragment in cases:
        with pytest.raises(ConfigError, match=fragment):
            velm.train(spec, problem=PENDULUM_CARD, out=tmp_path / "runs")
        res = CliRunner().invoke(app, ["train", "--env", spec, "--problem", PENDULUM_CARD, "--out",
                                       str(tmp_path / "runs")])
        assert res.exit_code == 2 and "error:" in res.output, spec
    assert not (tmp_path / "runs").exists()   # nothing was created


def test_problem_and_env_must_come_together_and_fit(tmp_path):
    out = tmp_path / "runs"
    with pytest.raises(ConfigError, match="card with dynamics"):
        velm.train(PENDULUM_SPEC, problem="pendulum", out=out)
    with pytest.raises(ConfigError, match="needs a problem card"):
        velm.train(gym.make("MountainCarContinuous-v0"), out=out)
    with pytest.raises(ConfigError, match="give the environment"):
        velm.train(problem=PENDULUM_CARD, out=out)
    with pytest.raises(ConfigError, match="not both"):
        velm.train("pendulum", env=PENDULUM_SPEC, problem=PENDULUM_CARD, out=out)
    with pytest.raises(ConfigError, match=r"observation space must be a Box of shape \(3,\)"):
        velm.train("MountainCarContinuous-v0", problem=PENDULUM_CARD, out=out)
    with pytest.raises(ConfigError, match="env cannot be overridden"):
        velm.train(PENDULUM_SPEC, problem=PENDULUM_CARD, out=out, overrides={"env": "x:y"})
    with pytest.raises(ConfigError, match="problem card without dynamics: give the environment"):
        velm.train(PENDULUM_CARD, out=out)
    res = CliRunner().invoke(app, ["train", PENDULUM_CARD, "--out", str(out)])
    assert res.exit_code == 2 and "problem card without dynamics" in res.output
    res = CliRunner().invoke(app, ["train", "pendulum", "--env", PENDULUM_SPEC, "--out", str(out)])
    assert res.exit_code == 2 and "needs a problem card" in res.output
    assert not out.exists()


def test_the_model_env_takes_a_reward_function_and_refuses_to_guess_one():
    card = load_card(PENDULUM_CARD)
    model = SymbolicModel(card.state_names, card.action_names, ["cos_th", "sin_th", "omega + 0.15*torque"], 0.0)
    with pytest.raises(ModelError, match="reward_fn"):
        LearnedModelEnv(model, card)
    import sympy

    reward = LearnedReward(card.state_names, card.action_names, -sympy.Symbol("omega") ** 2)
    env = LearnedModelEnv(model, card, seed=0, reward_fn=reward)
    s, _ = env.reset(options={"state": [1.0, 0.0, 0.5]})
    _, r, *_ = env.step([1.0])
    assert r == pytest.approx(-0.25)


def test_float32_observations_raise_the_model_eps_floor():
    """gymnasium's envs observe in float32: the learner sees float32 data and floors eps at its resolution
    (velm.model.learn), so an exact model of float32 data still contains the real transitions."""
    from velm.benchmarks import collect
    from velm.benchmarks.gym_env import ProblemEnv
    from velm.model import learn
    from velm.train.userenv import resolve_env

    card = load_card(PENDULUM_CARD)
    data = collect(ProblemEnv(resolve_env(PENDULUM_SPEC), card), 4, seed=0)
    model = learn(data, card, backend="sparse", seed=0)
    assert model.meta["float32_data"]
    assert model.meta["eps_floor_relative"] >= 2.0**-23
    assert np.all(model.eps >= 2.0**-23)  # the floor is relative to max(1, max |s'_i|)
