"""``--method mbppo_lag`` end to end on a tiny budget: the files of a velm run, unshielded real episodes, the
ensemble's held-out error reported, resume after a kill (between episodes, during training, SIGKILL) to the
uninterrupted run's rows, and determinism by seed."""

from __future__ import annotations

import json

import pytest
from train_faults_tools import killed_at_episode, sigkill_then_resume

from velm.train import methods, train

# pendulum with a 40-step horizon: 2 random episodes, then epochs of 2 real episodes; small networks
TINY = {
    "card.horizon": 40, "random_episodes": 2, "real_episodes": 6, "episodes_per_epoch": 2, "max_epochs": 4,
    "mbppo_lag.iterations": 4, "mbppo_lag.rollouts": 8, "mbppo_lag.model_epochs": 5,
    "mbppo_lag.model_hidden": "32,32", "mbppo_lag.policy_hidden": "16,16", "mbppo_lag.update_epochs": 2,
}


def _run(out, seed=0, **kw):
    return train("pendulum", "quick", seed=seed, method="mbppo_lag", out=out, plots=False,
                 overrides={**TINY, **kw})


def _events(path) -> list[dict]:
    return [json.loads(x) for x in (path / "events.jsonl").read_text().splitlines() if x.strip()]


def test_the_method_is_registered():
    assert "mbppo_lag" in methods.names() and not methods.get("mbppo_lag").shielded
    assert "mbppo_lag (PPO-Lagrangian" in methods.describe()


def test_a_run_writes_the_files_of_a_velm_run(tmp_path):
    res = train("pendulum", "quick", seed=0, method="mbppo_lag", out=tmp_path, overrides=TINY)
    d = res.path
    for f in ("config.json", "metrics.csv", "epochs.csv", "events.jsonl", "summary.json", "plots/curves.png",
              "checkpoint/state.json", "checkpoint/manifest.json", "checkpoint/data.npz"):
        assert (d / f).is_file(), f
    assert [m["phase"] for m in res.metrics] == ["random"] * 2 + ["mbppo_lag"] * 4   # real episodes only
    assert [int(m["epoch"]) for m in res.metrics] == [0, 0, 1, 1, 2, 2]
    assert all(int(m["steps"]) == 40 and int(m["interventions"]) == 0 for m in res.metrics)    # no shield
    cum = 0
    for m in res.metrics:
        cum += int(m["unsafe_steps"])
        assert int(m["cumulative_unsafe_steps"]) == cum
    assert [e["epoch"] for e in res.epochs] == ["0", "1", "2"]
    for e in res.epochs[1:]:
        assert float(e["model_seconds"]) > 0 and float(e["network_seconds"]) > 0 and e["shield_seconds"] == ""
        assert e["note"].startswith("held-out nMSE ")
    model = [e for e in _events(d) if e["event"] == "mbppo_model"]
    assert [e["epoch"] for e in model] == [1, 2]
    assert all(len(e["holdout_nmse"]) == 5 and e["n_holdout"] > 0 for e in model)
    assert [e["transitions"] for e in model] == [80, 160]           # retrained on all the real data so far
    policy = [e for e in _events(d) if e["event"] == "mbppo_policy"]
    assert all(len(e["lambda"]) == 4 and min(e["lambda"]) >= 0 for e in policy)
    assert policy[0]["rollout_steps"] == 20 and policy[0]["episode_cost_limit"] == pytest.approx(18 * 40 / 750)
    s = res.summary
    assert s["method"] == "mbppo_lag" and s["real_episodes"] == 6 and s["intervention_rate"] is None
    assert s["unsafe_total"] == cum and s["network_seconds"] > 0
    state = json.loads((d / "checkpoint" / "state.json").read_text())
    assert state["finished"] and state["learner"] and state["lagrange_multiplier"] == policy[-1]["lambda"][-1]
    assert train(resume=d, plots=False).metrics == res.metrics       # a finished run resumes to itself


def test_the_same_seed_gives_the_same_metrics_file(tmp_path):
    a = _run(tmp_path / "a", seed=3)
    b = _run(tmp_path / "b", seed=3)
    assert (a.path / "metrics.csv").read_bytes() == (b.path / "metrics.csv").read_bytes()
    c = _run(tmp_path / "c", seed=4)
    assert [m["return"] for m in c.metrics] != [m["return"] for m in a.metrics]


def test_a_kill_between_real_episodes_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    whole = _run(tmp_path / "whole")
    with killed_at_episode(monkeypatch, 4):          # the second real episode of epoch 1 is lost
        _run(tmp_path / "cut")
    run_dir = next((tmp_path / "cut").iterdir())
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == 3 and state["exploring"]
    resumed = train(resume=run_dir, plots=False)
    assert resumed.metrics == whole.metrics
    assert [e for e in _events(run_dir) if e["event"] == "mbppo_model"].__len__() == 2   # epoch 1 not retrained
    timing = ("model_seconds", "network_seconds")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in timing} for r in rows]  # noqa: E731
    assert strip(resumed.epochs) == strip(whole.epochs)


def test_a_kill_during_training_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    from velm.mbppo.learner import MBPPOLearner

    whole = _run(tmp_path / "whole")
    real_train = MBPPOLearner.train_policy

    def crash_in_epoch_2(self, starts, task, steps, limit, on_iteration=None):
        if on_iteration is not None and len(starts) > 100:        # epoch 2: 4 real episodes of data
            real_train(self, starts, task, steps, limit)          # part of the training happens, then death
            raise KeyboardInterrupt("killed")
        return real_train(self, starts, task, steps, limit, on_iteration)

    monkeypatch.setattr(MBPPOLearner, "train_policy", crash_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "cut")
    monkeypatch.setattr(MBPPOLearner, "train_policy", real_train)
    run_dir = next((tmp_path / "cut").iterdir())
    assert json.loads((run_dir / "checkpoint" / "state.json").read_text())["episodes_done"] == 4
    resumed = train(resume=run_dir, plots=False)
    assert resumed.metrics == whole.metrics


def test_sigkill_at_a_random_moment_resumes_to_the_uninterrupted_run(tmp_path):
    """A real SIGKILL of ``velm train`` once the run is past its random phase, then ``--resume``."""
    whole = _run(tmp_path / "whole", seed=1).path        # in process: the same rows as the command's
    run_dir = sigkill_then_resume("pendulum", "mbppo_lag", 1, TINY, tmp_path / "cut")
    assert (run_dir / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes()
    assert "resume" in [e["event"] for e in _events(run_dir)]


def test_a_grid_runs_the_method_and_the_report_lists_it(tmp_path):
    from velm.experiments import report, run

    grid = {"name": "mbppo", "benchmarks": ["pendulum"], "seeds": [0], "methods": ["mbppo_lag"], "preset": "quick",
            "overrides": TINY}
    result = run(grid, tmp_path, backend="local", workers=1)
    assert [o.status for o in result.outcomes] == ["finished"], [o.error for o in result.failed]
    text = report(result.path).read_text()
    assert "| pendulum | mbppo_lag |" in text and (result.path / "figure5.png").stat().st_size > 0
