"""The scenario bound on held-out residuals: its statement checked by simulation, and its edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from velm.errors import ModelError
from velm.model import scenario_bound
from velm.model.bound import delta_for


def test_delta_formula():
    d_dim, d_all = delta_for(200, 3, 0.05)
    assert d_dim == pytest.approx(math.log(3 / 0.05) / 200)
    assert d_all == pytest.approx(3 * d_dim)
    assert delta_for(5, 4, 0.01)[1] == 1.0  # capped: too little data for a useful statement


def test_eps_covers_every_held_out_residual_and_the_floor():
    rng = np.random.default_rng(0)
    R = rng.normal(size=(50, 3)) * [1.0, 1e-3, 0.0]
    b = scenario_bound(R, beta=0.05, inflation=1.0, floor=[0.0, 0.0, 1e-9])
    assert np.all(b.eps >= np.abs(R).max(axis=0))
    assert b.eps[2] == 1e-9
    b2 = scenario_bound(R, beta=0.05, inflation=1.5)
    assert np.allclose(b2.eps, 1.5 * np.abs(R).max(axis=0))
    assert b.n_holdout == 50 and b.confidence == pytest.approx(0.95)


def test_bad_residuals_are_refused():
    with pytest.raises(ModelError, match="NaN or inf"):
        scenario_bound(np.array([[1.0, np.nan]]), 0.05, 1.0)
    with pytest.raises(ModelError):
        scenario_bound(np.zeros((0, 2)), 0.05, 1.0)
    with pytest.raises(ModelError):
        scenario_bound(np.zeros((3, 2)), 0.05, 0.5)


@pytest.mark.parametrize("N", [30, 200])
def test_statement_holds_by_simulation(N):
    """With confidence 1 - beta (over the held-out draw), the exact probability that a fresh Gaussian
    residual leaves [-eps, eps] in any dimension is at most delta_M. Simulated over many held-out draws:
    the failure rate must not exceed beta (a delta of 1/N, say, fails this by far)."""
    rng = np.random.default_rng(N)
    n, beta, trials = 3, 0.1, 600
    sigma = np.array([1.0, 0.01, 5.0])
    failures = 0
    for _ in range(trials):
        R = rng.normal(size=(N, n)) * sigma
        b = scenario_bound(R, beta=beta, inflation=1.0)
        p_out = 2 * norm.sf(b.eps / sigma)  # exact per-dimension exceedance probability
        p_any = 1 - np.prod(1 - p_out)
        failures += p_any > b.delta
    rate = failures / trials
    assert rate <= beta + 3 * math.sqrt(beta * (1 - beta) / trials), rate


def test_the_simulation_would_catch_a_wrong_delta():
    rng = np.random.default_rng(1)
    N, n, trials = 200, 3, 300
    bad = 0
    for _ in range(trials):
        R = rng.normal(size=(N, n))
        eps = np.abs(R).max(axis=0)
        p_any = 1 - np.prod(1 - 2 * norm.sf(eps))
        bad += p_any > n / N / 3  # an over-optimistic delta_M
    assert bad / trials > 0.3
