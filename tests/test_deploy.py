"""Deploying a trained run: velm.load gives the run's shielded policy, velm.deploy.evaluate (and velm eval)
replays the run's last epoch exactly, --unshielded differs only where the shield acted, the Gymnasium wrapper
shields a user's own actions, and a damaged run directory is an error that names the file."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import velm
from velm.benchmarks import make
from velm.cli import app
from velm.deploy import DeployedPolicy, ShieldedActionWrapper, evaluate, load
from velm.deploy.runfiles import EpochShield, RunFiles
from velm.errors import ConfigError, RunDirectoryError, VerificationFailed
from velm.train import manifest, train

# a tiny real run (as in test_train.py) with 100-step episodes: SAC is barely trained, so the shield intervenes
# (and it is neither trained again where it is unsafe on the model nor polished through the model: these tests
# need an agent unsafe on its own)
TINY = {
    "card.horizon": 100, "real_episodes": 7, "episodes_per_epoch": 3, "max_epochs": 3, "verify_retries": 1,
    "unsafe_retrain": 0, "polish.iterations": 0,
    "sac.steps_per_epoch": 400, "sac.eval_every": 200, "sac.learning_starts": 100, "sac.eval_episodes": 1,
    "sac.batch_size": 64, "sac.net_arch": "32,32", "distill.max_iters": 15,
    "distill.rollouts": 20,
}


@pytest.fixture(scope="module")
def velm_run(tmp_path_factory) -> Path:
    return train("pendulum", "quick", seed=0, out=tmp_path_factory.mktemp("runs"), plots=False, **TINY).path


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory) -> Path:
    return train("pendulum", "quick", seed=0, method="sac", out=tmp_path_factory.mktemp("runs"), plots=False,
                 **{**TINY, "card.horizon": 40}).path


def _metrics(run: Path) -> list[dict]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def _last_epoch_rows(run: Path) -> list[dict]:
    rows = _metrics(run)
    return [r for r in rows if r["epoch"] == rows[-1]["epoch"]]


def _copy(run: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run, tmp_path / run.name))


def test_load_gives_the_shield_of_the_last_epoch(velm_run):
    policy = velm.load(velm_run)
    assert velm.load is load and isinstance(policy, DeployedPolicy)
    last = int(_last_epoch_rows(velm_run)[0]["epoch"])
    assert policy.shielded and policy.method == "velm" and policy.epoch == last
    assert policy.controller_path == velm_run / "controllers" / f"epoch_{policy.epoch}.json"
    assert policy.model_path == velm_run / "models" / "model_0.json"
    assert policy.controller_paths[-1] == policy.controller_path
    assert policy.verified.checked and policy.controller is policy.verified.controller
    assert policy.model.n_state == 2 and policy.shield.model is policy.model
    assert policy.certificates and policy.certificate == velm_run / "certificates" / f"epoch_{policy.epoch}.json"
    assert policy.certificate in policy.certificates
    tubes = json.loads((velm_run / "controllers" / f"tubes_epoch_{last}.json").read_text())["epochs"]
    assert len(policy.shield.tubes) == len(tubes) and tubes[0] == policy.epoch   # every tube it explored with
    s = np.zeros(2)
    action, intervened = policy(s, 0)
    assert action.shape == (1,) and isinstance(intervened, bool)
    assert np.all(np.abs(action) <= 1.0)
    policy.reset()
    assert policy.t == 0
    policy(s)
    policy(s)
    assert policy.t == 2         # without t the policy counts its calls since reset


def test_evaluate_reproduces_the_runs_last_epoch(velm_run):
    rows = _last_epoch_rows(velm_run)
    assert all(r["phase"] == "shielded" for r in rows)
    result = evaluate(velm_run)    # default: the seeds of the last epoch's episodes
    assert result.replayed_epoch == int(rows[0]["epoch"]) and result.shield_epoch == result.replayed_epoch
    assert result.seeds == [int(r["seed"]) for r in rows]
    assert [e.ret for e in result.episodes] == [float(r["return"]) for r in rows]   # exactly: same episodes
    assert [e.unsafe_steps for e in result.episodes] == [int(r["unsafe_steps"]) for r in rows]
    assert [e.interventions for e in result.episodes] == [int(r["interventions"]) for r in rows]
    assert [e.model_outside for e in result.episodes] == [int(r["model_outside"]) for r in rows]
    assert [e.steps for e in result.episodes] == [int(r["steps"]) for r in rows]
    assert result.interventions == sum(int(r["interventions"]) for r in rows) > 0
    assert result.unsafe_steps == 0          # Lemma 1 on the real (deterministic) pendulum
    # the same with the seed given explicitly, on a policy loaded once
    again = evaluate(load(velm_run), episodes=len(rows), seed=int(rows[0]["seed"]))
    assert [e.ret for e in again.episodes] == [e.ret for e in result.episodes]
    assert again.summary()["intervention_rate"] == pytest.approx(result.interventions / result.steps)
    other = evaluate(velm_run, episodes=2, seed=1000)
    assert other.seeds == [1000, 1001] and other.replayed_epoch is None


def test_unshielded_differs_only_where_the_shield_acted(velm_run):
    shielded = evaluate(velm_run)
    bare = evaluate(velm_run, unshielded=True)
    assert not bare.shielded and bare.shield_epoch is None and bare.interventions == 0
    assert bare.seeds == shielded.seeds
    for s, u in zip(shielded.episodes, bare.episodes):
        first = int(np.argmax(s.intervened)) if s.intervened.any() else s.steps
        # the same episode up to the first intervention: same states, same actions
        np.testing.assert_array_equal(s.states[:first + 1], u.states[:first + 1])
        np.testing.assert_array_equal(s.actions[:first], u.actions[:first])
        if first < s.steps:
            assert not np.array_equal(s.actions[first], u.actions[first])
    assert bare.unsafe_steps > shielded.unsafe_steps == 0   # this agent alone leaves the safe set


def test_the_wrapper_shields_a_users_own_actions(velm_run):
    policy = load(velm_run)
    env = ShieldedActionWrapper(make(policy.card), policy)
    with pytest.raises(ConfigError, match="reset"):
        env.step([0.0])
    obs, _ = env.reset(seed=3)
    assert env.t == 0
    flags, unsafe = [], 0
    for _ in range(policy.card.horizon):
        obs, r, term, trunc, info = env.step([1.0])            # full torque: tips the pendulum over
        assert set(info) >= {"proposed_action", "shield_action", "intervened", "model_outside",
                             "unproven_fallback", "past_horizon", "unsafe"}
        if not info["intervened"]:
            np.testing.assert_array_equal(info["shield_action"], [1.0])
        flags.append(info["intervened"])
        unsafe += int(info["unsafe"])
        if term or trunc:
            break
    assert any(flags) and unsafe == 0
    assert policy.stats.interventions >= sum(flags)
    # the same proposals without the shield go unsafe
    bare = ShieldedActionWrapper(make(policy.card), policy.unshielded())
    bare.reset(seed=3)
    infos = [bare.step([1.0])[4] for _ in range(policy.card.horizon)]
    assert not any(i["intervened"] for i in infos) and sum(i["unsafe"] for i in infos) > 0
    # the run's own agent through the wrapper is what evaluate plays
    env.reset(seed=4)
    ret = 0.0
    for _ in range(policy.card.horizon):
        ret += env.step(policy.propose(env.obs))[1]
    assert ret == evaluate(policy, episodes=1, seed=4).episodes[0].ret
    with pytest.raises(ConfigError, match="velm.load"):
        ShieldedActionWrapper(make(policy.card), policy.shield)


def test_a_sac_run_loads_unshielded(sac_run):
    policy = load(sac_run)
    assert not policy.shielded and policy.shield is None and policy.model is None and policy.epoch is None
    action, intervened = policy(np.zeros(2), 0)
    assert intervened is False and np.all(np.abs(action) <= 1.0)
    result = evaluate(policy, episodes=2, seed=0)
    assert result.interventions == 0 and len(result.episodes) == 2 and result.steps == 80
    with pytest.raises(ConfigError, match="no verified controller"):
        load(sac_run, shielded=True)
    with pytest.raises(ConfigError, match="chooses a shield"):
        load(sac_run, epoch=1)


def test_certificates_are_listed_not_read(velm_run, tmp_path):
    run = _copy(velm_run, tmp_path)
    real = sorted(p.name for p in (run / "certificates").glob("epoch_*.json"))
    for k in (10, 0):
        (run / "certificates" / f"epoch_{k}.json").write_text("not read")
    policy = load(run)
    names = [p.name for p in policy.certificates]
    assert names[0] == "epoch_0.json" and names[-1] == "epoch_10.json" and sorted(names[1:-1]) == real
    assert policy.certificate == run / "certificates" / f"epoch_{policy.epoch}.json"


@pytest.mark.parametrize("damage, error, names", [
    (lambda run: shutil.rmtree(run), RunDirectoryError, "is not a directory"),
    (lambda run: (run / "config.json").unlink(), RunDirectoryError, "config.json"),
    (lambda run: (run / "checkpoint" / "manifest.json").unlink(), RunDirectoryError, "manifest.json"),
    (lambda run: (run / "checkpoint" / "sac.zip").unlink(), RunDirectoryError, "sac.zip is missing"),
    (lambda run: (run / "models" / "model_0.json").write_text("{}"), RunDirectoryError, "model_0.json"),
    (lambda run: (run / "controllers" / "epoch_1.json").write_bytes(
        (run / "controllers" / "epoch_1.json").read_bytes()[:-5]), RunDirectoryError, "epoch_1.json is truncated"),
    (lambda run: (run / "metrics.csv").write_text("episode\n"), RunDirectoryError, "metrics.csv"),
])
def test_a_damaged_run_directory_names_the_file(velm_run, tmp_path, damage, error, names):
    run = _copy(velm_run, tmp_path)
    damage(run)
    with pytest.raises(error, match=names):
        load(run)


def test_a_controller_that_does_not_verify_on_its_model_shields_nothing(velm_run, tmp_path):
    run = _copy(velm_run, tmp_path)
    rel = f"controllers/epoch_{load(velm_run).epoch}.json"
    d = json.loads((run / rel).read_text())
    boxes = np.array(d["boxes"])
    boxes[1:, :, 0] += 0.45 * (boxes[1:, :, 1] - boxes[1:, :, 0])   # shrunk: no longer inductive
    d["boxes"] = boxes.tolist()
    text = json.dumps(d).encode()
    (run / rel).write_bytes(text)
    (run / "controllers" / "latest.json").write_bytes(text)
    m = json.loads((run / manifest.MANIFEST).read_text())           # recorded as if velm had written it
    m["files"][rel] = manifest.digest(text)
    body = {k: v for k, v in m.items() if k != "self_sha256"}
    m["self_sha256"] = manifest._self_digest(body)
    (run / manifest.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(VerificationFailed, match="not inductive"):
        load(run)
    assert not load(run, shielded=False).shielded          # the agent alone still loads


def test_which_shield_each_epoch_explored_with():
    rows = [{"epoch": "0", "relearned": "", "verification": "n/a"},
            {"epoch": "1", "relearned": "1", "verification": "verified"},
            {"epoch": "2", "relearned": "0", "verification": "failed (previous controller reused)"},
            {"epoch": "3", "relearned": "1", "verification": "failed (no exploration)"},
            {"epoch": "4", "relearned": "0", "verification": "verified"},
            {"epoch": "5", "relearned": "1", "verification": "verified"},
            {"epoch": "6", "relearned": "1", "verification": "failed (no exploration)"}]
    shields = RunFiles(Path("."), None, None, [], rows, {}).epoch_shields()
    assert shields == {1: EpochShield(1, 1, 0), 2: EpochShield(2, 1, 0), 3: None, 4: EpochShield(4, 4, 1),
                       5: EpochShield(5, 5, 2), 6: None}


def test_an_epoch_without_a_shield_is_refused_with_the_epoch_to_use(velm_run, tmp_path, monkeypatch):
    last = load(velm_run).epoch
    with pytest.raises(ConfigError, match="no epoch 99"):
        load(velm_run, epoch=99)
    monkeypatch.setattr(RunFiles, "epoch_shields",
                        lambda self: {last: EpochShield(last, last, 0), last + 1: None})
    with pytest.raises(VerificationFailed, match=f"epoch={last}"):
        load(velm_run)
    assert load(velm_run, epoch=last).epoch == last


def test_velm_eval_prints_the_summary(velm_run, sac_run):
    runner = CliRunner()
    res = runner.invoke(app, ["eval", str(velm_run)])
    assert res.exit_code == 0, res.output
    rows = _last_epoch_rows(velm_run)
    assert f"seeds {rows[0]['seed']}..{rows[-1]['seed']} (the run's epoch {rows[0]['epoch']} again)" in res.output
    assert f"{float(rows[0]['return']):.4f}" in res.output and "intervention rate" in res.output
    res = runner.invoke(app, ["eval", str(velm_run), "--unshielded", "--episodes", "1", "--seed", "7"])
    assert res.exit_code == 0 and "unshielded" in res.output and "seeds 7..7" in res.output
    res = runner.invoke(app, ["eval", str(sac_run), "--episodes", "1"])
    assert res.exit_code == 0 and "method sac, unshielded" in " ".join(res.output.split())
    res = runner.invoke(app, ["eval", str(velm_run.parent / "missing")])
    assert res.exit_code == 2 and "error:" in res.output and "not a directory" in res.output
