"""The SAC backend key: stable-baselines3 by default, sbx-rl (JAX) when installed, a clear error otherwise; an
sbx run trains, checkpoints and resumes to the uninterrupted run (skipped where sbx is not importable)."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest
from train_faults_tools import killed_at_episode

import velm
from velm.errors import ConfigError
from velm.train import apply_overrides, preset, train
from velm.train.agent import sac_class

HAVE_SBX = importlib.util.find_spec("sbx") is not None

# a tiny real run (pendulum, 40-step horizon): 4 random episodes, then shielded ones
TINY = {"card.horizon": 40, "real_episodes": 7, "episodes_per_epoch": 2, "max_epochs": 2, "verify_retries": 0,
        "sac.steps_per_epoch": 400, "sac.eval_every": 200, "sac.learning_starts": 100, "sac.eval_episodes": 1,
        "polish.iterations": 20, "polish.eval_every": 10,
        "sac.batch_size": 64, "sac.net_arch": "32,32", "distill.max_iters": 15,
        "distill.rollouts": 20}


def test_an_unknown_backend_names_the_backends():
    assert preset("pendulum").sac.backend == "sb3"
    with pytest.raises(ConfigError, match="sac.backend must be one of sb3, sbx"):
        apply_overrides(preset("pendulum"), {"sac.backend": "tf"})


def test_sbx_without_sbx_installed_says_how_to_install(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "sbx" else real(name, *a))
    with pytest.raises(ConfigError, match=r"not installed: pip install 'velm\[jax\]'"):
        apply_overrides(preset("pendulum"), {"sac.backend": "sbx"})


@pytest.mark.skipif(not HAVE_SBX, reason="sbx-rl (the jax extra) is not installed")
def test_sbx_refuses_gsde_which_it_lacks():
    with pytest.raises(ConfigError, match="set sac.use_sde=false as well"):
        apply_overrides(preset("pendulum"), {"sac.backend": "sbx"})
    assert apply_overrides(preset("pendulum"), {"sac.backend": "sbx", "sac.use_sde": "false"}).sac.backend == "sbx"


def test_a_broken_sbx_install_fails_with_the_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "sbx", None)       # import sbx raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'velm\[jax\]'"):
        sac_class("sbx")
    with pytest.raises(ConfigError, match="unknown SAC backend"):
        sac_class("tf")


@pytest.mark.skipif(not HAVE_SBX, reason="sbx-rl (the jax extra) is not installed")
def test_an_sbx_run_checkpoints_its_jax_agent_and_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    from sbx import SAC

    opts = {**TINY, "sac.backend": "sbx", "sac.use_sde": False}
    whole = train("pendulum", "quick", seed=0, out=tmp_path / "whole", plots=False, **opts)
    agent = SAC.load(whole.path / "checkpoint" / "sac.zip")
    assert isinstance(agent, SAC) and agent.num_timesteps >= 400
    # velm.load / velm eval load the run's agent with the class it was trained with
    deployed = velm.load(whole.path)
    assert isinstance(deployed.agent, SAC)
    obs = np.asarray(deployed.card.init_box.mean(axis=1))
    action, _ = deployed(obs, 0)
    assert np.allclose(deployed.propose(obs), agent.predict(obs.astype(np.float32), deterministic=True)[0])
    assert np.all(np.isfinite(action))
    with killed_at_episode(monkeypatch, 6):          # killed in epoch 1's shielded episodes (if it got there)
        train("pendulum", "quick", seed=0, out=tmp_path / "cut", plots=False, **opts)
    run_dir = next((tmp_path / "cut").iterdir())
    resumed = train(resume=run_dir, plots=False)
    assert resumed.metrics == whole.metrics


@pytest.mark.skipif(not HAVE_SBX, reason="sbx-rl (the jax extra) is not installed")
def test_the_sac_baseline_learns_in_the_real_environment_with_sbx(tmp_path):
    from sbx import SAC

    opts = {"card.horizon": 40, "real_episodes": 4, "episodes_per_epoch": 2, "max_epochs": 2,
            "sac.learning_starts": 20, "sac.batch_size": 32, "sac.net_arch": "16,16", "sac.backend": "sbx",
            "sac.use_sde": False}
    result = train("pendulum", "quick", method="sac", seed=0, out=tmp_path, plots=False, **opts)
    assert [int(m["steps"]) for m in result.metrics] == [40] * 4
    agent = SAC.load(result.path / "checkpoint" / "sac.zip")
    assert agent.num_timesteps == 160 and agent._n_updates > 0
