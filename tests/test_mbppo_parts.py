"""MBPPO-Lagrangian's parts: the multiplier's update rule, the ensemble's held-out error, the cost-limit
scaling and the settings' checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from velm.errors import ConfigError, ModelError
from velm.mbppo.config import MBPPOConfig
from velm.mbppo.ensemble import DynamicsEnsemble, holdout_mask
from velm.mbppo.lagrange import LagrangeMultiplier
from velm.mbppo.ppo import gae
from velm.train import apply_overrides, preset


def test_lambda_rises_while_the_cost_exceeds_the_limit():
    lam = LagrangeMultiplier(init=0.0, lr=5e-2)
    values = [lam.update(measured_cost=5.0, limit=2.0) for _ in range(20)]
    assert values[0] > 0.0
    assert all(b > a for a, b in zip(values, values[1:]))      # strictly rising, step after step
    assert values[-1] == pytest.approx(1.0, rel=0.05)          # Adam: about lr per step while the sign holds


def test_lambda_falls_to_exactly_zero_when_the_cost_is_below_the_limit():
    lam = LagrangeMultiplier(init=0.0, lr=5e-2)
    for _ in range(20):
        lam.update(measured_cost=5.0, limit=2.0)
    high = lam.value
    values = [lam.update(measured_cost=0.0, limit=2.0) for _ in range(200)]
    # Adam's momentum carries lambda on for a few steps after the sign flips, then it falls monotonically
    peak = int(np.argmax(values))
    assert peak < 10 and values[peak] < 1.5 * high
    assert all(b <= a for a, b in zip(values[peak:], values[peak + 1:]))
    assert values[-1] == 0.0 and min(values) == 0.0            # projected onto lambda >= 0, never negative
    assert lam.update(measured_cost=2.0, limit=2.0) == 0.0     # at the limit it stays put


def test_lambda_checkpoint_round_trip_continues_identically():
    a = LagrangeMultiplier(0.3, 5e-2)
    for c in (4.0, 1.0, 3.0):
        a.update(c, 2.0)
    b = LagrangeMultiplier(0.0, 5e-2)
    b.load_state_dict(a.state_dict())
    assert [a.update(c, 2.0) for c in (0.0, 5.0)] == [b.update(c, 2.0) for c in (0.0, 5.0)]


def _linear_data(n: int, rng: np.random.Generator):
    A = np.array([[1.0, 0.05], [-0.1, 0.98]])
    B = np.array([[0.0], [0.2]])
    S = rng.uniform(-1, 1, size=(n, 2))
    U = rng.uniform(-1, 1, size=(n, 1))
    return S, U, S @ A.T + U @ B.T


def test_the_ensembles_held_out_error_is_reported_and_small_on_a_linear_system():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    S, U, S2 = _linear_data(2000, rng)
    ens = DynamicsEnsemble(2, 1, MBPPOConfig(model_epochs=60))
    report = ens.fit(S, U, S2, rng)
    assert len(report.holdout_nmse) == 5 and report.n_fit + report.n_holdout == 2000
    assert abs(report.n_holdout - 400) <= 2
    assert report.mean_nmse < 0.01 and max(report.holdout_nmse) < 0.02
    assert max(report.holdout_rmse) < 0.01             # next-state error in the states' own units
    d = report.as_dict()
    assert d["mean_holdout_nmse"] == report.mean_nmse and d["holdout_nmse"] == report.holdout_nmse
    # predictions through any member agree with the system on fresh points
    S_new, U_new, S2_new = _linear_data(50, rng)
    pred = ens.predict(torch.as_tensor(S_new, dtype=torch.float32), torch.as_tensor(U_new, dtype=torch.float32),
                       torch.arange(50) % 5)
    assert np.max(np.abs(pred.numpy() - S2_new)) < 0.05


def test_the_held_out_error_exposes_a_system_the_ensemble_cannot_predict():
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    S = rng.uniform(-1, 1, size=(1000, 2))
    U = rng.uniform(-1, 1, size=(1000, 1))
    S2 = S + rng.normal(size=(1000, 2))               # the change is pure noise: nothing to learn
    report = DynamicsEnsemble(2, 1, MBPPOConfig(model_epochs=20)).fit(S, U, S2, rng)
    assert report.mean_nmse > 0.8


def test_too_few_transitions_are_a_model_error():
    S = np.zeros((2, 2))
    with pytest.raises(ModelError, match="too few finite real transitions"):
        DynamicsEnsemble(2, 1, MBPPOConfig()).fit(S, np.zeros((2, 1)), S, np.random.default_rng(0))


def test_a_transition_held_out_once_is_held_out_in_every_later_fit():
    small, large = holdout_mask(300, 0.2), holdout_mask(3000, 0.2)
    assert np.array_equal(large[:300], small)
    for n in (50, 300, 3000):
        assert abs(holdout_mask(n, 0.2).mean() - 0.2) < 0.03                  # about the fraction, in every prefix
    assert 0 < holdout_mask(3000, 0.2)[:1500].sum() < holdout_mask(3000, 0.2).sum()   # spread over the data


def test_gae_on_a_truncated_rollout_bootstraps_the_tail():
    rewards = torch.tensor([[1.0], [1.0]])
    values = torch.tensor([[0.5], [0.25]])
    adv, ret = gae(rewards, values, torch.tensor([2.0]), gamma=0.5, lam=1.0)
    # return of step 1: 1 + 0.5 * 2; of step 0: 1 + 0.5 * (1 + 0.5 * 2)
    assert ret[:, 0].tolist() == pytest.approx([2.0, 2.0])
    assert adv[:, 0].tolist() == pytest.approx([1.5, 1.75])


def test_the_cost_limit_scales_with_the_horizon():
    cfg = MBPPOConfig()
    assert cfg.episode_cost_limit(750) == pytest.approx(18.0)      # the reference's episode
    assert cfg.episode_cost_limit(100) == pytest.approx(2.4)       # the same per-step budget, 0.024
    assert cfg.rollout_steps(100) == 50 and cfg.rollout_cost_limit(100) == pytest.approx(1.2)
    assert cfg.rollout_steps(300) == 150 and cfg.rollout_cost_limit(300) == pytest.approx(3.6)
    small = MBPPOConfig(beta=0.001)
    assert small.rollout_steps(100) == 1 and small.rollout_cost_limit(100) == pytest.approx(0.024)


@pytest.mark.parametrize("key, value", [("beta", 0.0), ("beta", 1.5), ("cost_limit", -1.0), ("lambda_lr", 0.0),
                                        ("holdout_fraction", 1.0), ("ensemble_size", 0), ("model_hidden", ()),
                                        ("gamma", 0.0)])
def test_the_settings_are_checked(key, value):
    with pytest.raises(ConfigError, match=f"mbppo_lag.{key}"):
        MBPPOConfig(**{key: value})


def test_the_settings_are_a_section_of_the_training_configuration():
    cfg = apply_overrides(preset("pendulum", method="mbppo_lag"), {"mbppo_lag.beta": "0.25",
                                                                   "mbppo_lag.cost_limit": "0"})
    assert cfg.mbppo_lag.beta == 0.25 and cfg.mbppo_lag.cost_limit == 0.0
    with pytest.raises(ConfigError, match="mbppo_lag.beta"):
        apply_overrides(cfg, {"mbppo_lag.beta": "2"})
    with pytest.raises(ConfigError):
        apply_overrides(cfg, {"mbppo_lag.no_such_key": "1"})
