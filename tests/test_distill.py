"""Algorithm 3 pieces: least-squares initialisation, configuration, policy adapters, failure reporting,
coordinates, and the inductiveness of the final sets (sampled and re-checked soundly)."""

import time

import numpy as np
import pytest

import velm.benchmarks as vb
from velm.control import (
    DistillConfig,
    SynthesisFailure,
    VerifiedController,
    approximate,
    approximate_card,
    as_batch_policy,
    box_losses,
    check_inductive,
    ridge_init,
)
from velm.control.coords import interval_matvec, interval_matvec_point, modal_coordinates
from velm.errors import ConfigError
from velm.model import SymbolicModel
from velm.bench.shield import heuristic_policy, learned_model


def test_ridge_init_recovers_a_linear_policy():
    rng = np.random.default_rng(0)
    H, R, n, m = 7, 50, 3, 2
    K = rng.normal(size=(H, m, n))
    b = rng.normal(size=(H, m))
    S = rng.normal(size=(H + 1, R, n))
    A = np.einsum("hmn,hrn->hrm", K, S[:H]) + b[:, None]
    K2, b2 = ridge_init(S, A, ridge=0.0)
    assert np.allclose(K2, K) and np.allclose(b2, b)


def test_config_validation_and_presets():
    with pytest.raises(ConfigError):
        DistillConfig(top_b=5, directions=3)
    with pytest.raises(ConfigError):
        DistillConfig(search_sets="boxes")
    with pytest.raises(ConfigError, match="unknown key 'distill.learning_rate'; distill keys: alpha, "):
        DistillConfig.for_benchmark("pendulum", learning_rate=1)
    with pytest.raises(ConfigError, match="distill.max_iters: expected an integer"):
        DistillConfig.for_benchmark("pendulum", max_iters="many")
    c = DistillConfig.for_benchmark("cartpole", max_iters=3)
    assert c.directions == 10 and c.rollouts == 500 and c.max_iters == 3
    d = DistillConfig()
    assert (d.directions, d.top_b, d.alpha, d.nu, d.lambda0, d.lambda_lr, d.rollouts) == \
        (3, 2, 1e-3, 1e-3, 0.5, 0.05, 100)


def test_reach_settings_come_from_reach_options():
    from velm.reach.options import ReachOptions

    d = DistillConfig()
    assert d.reach == ReachOptions()   # order, cutoff, remainder queue: the engine's defaults, written once
    kw = d.reach_kwargs(state_clip=None)
    assert {k: kw[k] for k in ReachOptions.names()} == {k: getattr(ReachOptions(), k) for k in ReachOptions.names()}
    assert DistillConfig.for_benchmark("pendulum", **{"reach.order": 5}).reach.order == 5
    with pytest.raises(ConfigError, match="distill.reach: reach option order must be in"):
        DistillConfig.for_benchmark("pendulum", **{"reach.order": 0})
    with pytest.raises(ConfigError, match="reach must be"):
        DistillConfig(reach={"order": 4})


def test_policy_adapters():
    import torch

    net = torch.nn.Linear(2, 1)
    with torch.no_grad():
        net.weight[:] = torch.tensor([[1.0, -2.0]])
        net.bias[:] = 0.5
    S = np.array([[1.0, 1.0], [0.0, 2.0]])
    assert np.allclose(as_batch_policy(net, 1)(S), [[-0.5], [-3.5]])

    class SB3Like:
        def predict(self, obs, deterministic=False):
            assert deterministic
            return obs[:, :1] * 2, None

    assert np.allclose(as_batch_policy(SB3Like(), 1)(S), [[2.0], [0.0]])
    assert np.allclose(as_batch_policy(lambda X: X.sum(axis=1), 1)(S), [[2.0], [2.0]])
    with pytest.raises(ConfigError):
        as_batch_policy(42, 1)


def test_interval_matvec_is_sound_and_modal_coordinates_are_exact():
    rng = np.random.default_rng(4)
    A = np.array([[1.0, 0.02], [-0.2, 0.9]])
    c = modal_coordinates(A)
    assert not c.identity
    from fractions import Fraction
    T = [[Fraction(float(x)) for x in row] for row in c.T]
    Ti = [[Fraction(int(q.p), int(q.q)) for q in row] for row in c.Tinv_exact.tolist()]
    prod = [[sum(T[i][k] * Ti[k][j] for k in range(2)) for j in range(2)] for i in range(2)]
    assert prod == [[1, 0], [0, 1]]  # the inverse is exact
    for _ in range(200):
        lo = rng.normal(size=2)
        hi = lo + rng.uniform(0, 1, 2)
        x = [Fraction(float(v)) for v in rng.uniform(lo, hi)]
        zlo, zhi = interval_matvec(c.T, np.zeros((2, 2)), lo, hi)
        z = [sum(T[i][k] * x[k] for k in range(2)) for i in range(2)]
        assert all(Fraction(float(zlo[i])) <= z[i] <= Fraction(float(zhi[i])) for i in range(2))
        plo, phi = interval_matvec_point(c.T.tolist(), lo.tolist(), hi.tolist())
        assert all(Fraction(plo[i]) <= z[i] <= Fraction(phi[i]) for i in range(2))
        xp = [float(v) for v in x]  # a point: the enclosure must still contain the exact product
        plo, phi = interval_matvec_point(c.T.tolist(), xp, xp)
        zp = [sum(T[i][k] * Fraction(xp[k]) for k in range(2)) for i in range(2)]
        assert all(Fraction(plo[i]) <= zp[i] <= Fraction(phi[i]) for i in range(2))
        back = c.to_s(np.stack([zlo, zhi], -1))
        assert all(back[i, 0] <= x[i] <= back[i, 1] for i in range(2))


def test_unverifiable_problem_is_a_reported_failure_within_the_caps():
    card = vb.card("pendulum")
    model = card.true_model(eps=1e-3)
    # the initial box already violates |theta| <= 0.4 after one step, whatever the action
    init = np.array([[0.45, 0.5], [0.0, 0.01]])
    start = time.perf_counter()
    res = approximate(model, lambda S: np.zeros((len(S), 1)), card.spec_obj(), init, card.horizon,
                      card.action_low, card.action_high, config=DistillConfig(max_iters=3, max_seconds=20))
    assert time.perf_counter() - start < 90  # generous: the first call may compile the kernels
    assert isinstance(res, SynthesisFailure) and not isinstance(res, VerifiedController)
    assert not res and not res.verified and res.safety_loss > 0
    assert res.iterations <= 3 and "no controller verified" in res.reason
    assert len(res.history) == res.iterations + 1


def test_time_cap_is_respected():
    card = vb.card("pendulum")
    model = card.true_model(eps=1e-3)
    init = np.array([[0.45, 0.5], [0.0, 0.01]])
    start = time.perf_counter()
    res = approximate(model, lambda S: np.zeros((len(S), 1)), card.spec_obj(), init, card.horizon,
                      card.action_low, card.action_high, config=DistillConfig(max_iters=10**6, max_seconds=1.0))
    assert not res.verified and "time cap" in res.reason
    assert time.perf_counter() - start < 60  # 10**6 iterations would take hours; the first call may compile the kernels


@pytest.fixture(scope="module")
def pendulum_verified():
    card = vb.card("pendulum")
    model = learned_model(card, seed=0)
    res = approximate_card(card, model, heuristic_policy(card, model))
    assert res.verified, getattr(res, "reason", "")
    return card, model, res


def test_final_sets_are_inductive_sampled(pendulum_verified):
    card, model, v = pendulum_verified
    rng = np.random.default_rng(0)
    c = v.coords
    Sbox = v.s_boxes
    H = v.controller.horizon
    checked = 0
    for i in range(H):
        # sample s-states whose z = T s lies in B_i (rejection from the s-space enclosure), plus corners
        S = rng.uniform(Sbox[i, :, 0], Sbox[i, :, 1], size=(4000, model.n_state))
        Z = c.z_of(S)
        S = S[np.all((Z >= v.boxes[i, :, 0]) & (Z <= v.boxes[i, :, 1]), axis=1)][:300]
        A = v.controller_z(c.z_of(S), i)
        W = rng.choice([-1.0, 1.0], size=S.shape) * model.eps * (1 - 1e-9)
        Zn = c.z_of(model.predict(S, A) + W)
        tol = 1e-9 * (v.boxes[i + 1, :, 1] - v.boxes[i + 1, :, 0])
        assert np.all(Zn >= v.boxes[i + 1, :, 0] - tol) and np.all(Zn <= v.boxes[i + 1, :, 1] + tol)
        checked += len(S)
    assert checked > 100 * H


def test_final_sets_pass_the_sound_rechecks(pendulum_verified):
    card, model, v = pendulum_verified
    ok, bad = check_inductive(model, v.controller_z, v.boxes, DistillConfig().reach_kwargs(), v.coords)
    assert ok and bad.size == 0
    loss = box_losses(card.spec_obj(), v.s_boxes)
    assert np.all(loss[1:] == 0.0) and v.safety_loss == 0.0
    init = np.stack([card.init_low, card.init_high], -1)
    z0 = v.coords.to_z(init)
    assert np.all(v.boxes[0, :, 0] <= z0[:, 0]) and np.all(z0[:, 1] <= v.boxes[0, :, 1])
    # the re-check has teeth: shrink one box and it must fail
    shrunk = v.boxes.copy()
    mid = shrunk[H_MID := len(shrunk) // 2].mean(axis=-1)
    shrunk[H_MID, :, 0] = mid - 1e-6
    shrunk[H_MID, :, 1] = mid + 1e-6
    ok2, bad2 = check_inductive(model, v.controller_z, shrunk, DistillConfig().reach_kwargs(), v.coords)
    assert not ok2 and (H_MID - 1) in bad2.tolist()


def test_verified_controller_keeps_its_history(pendulum_verified, tmp_path):
    _, _, v = pendulum_verified
    assert v.reach_calls >= 2 and v.iterations == len(v.history) - 1 and v.seconds > 0
    assert all({"imitation", "safety", "lambda"} <= set(h) for h in v.history)
    v.save(tmp_path / "v.json")
    w = VerifiedController.load(tmp_path / "v.json")
    assert np.array_equal(w.boxes, v.boxes) and np.array_equal(w.coords.T, v.coords.T)
    assert np.allclose(w.controller_z.K, v.controller_z.K)


def test_model_must_match_policy_and_box():
    m = SymbolicModel(["x"], ["u"], ["x + u"], eps=0.0)
    with pytest.raises(ConfigError):
        approximate(m, lambda S: S, vb.card("pendulum").spec_obj(), np.zeros((2, 2)), 5, [-1], [1])


def test_sb3_policy_adapter():
    from stable_baselines3 import SAC

    import velm

    env = velm.make("pendulum")
    agent = SAC("MlpPolicy", env, seed=0, device="cpu", learning_starts=10**9)
    S = np.random.default_rng(0).uniform(-0.3, 0.3, size=(5, 2))
    for obj in (agent, agent.policy):
        A = as_batch_policy(obj, 1)(S)
        expect, _ = agent.predict(S.astype(np.float32), deterministic=True)
        assert A.shape == (5, 1) and np.allclose(A, expect) and np.all(np.abs(A) <= 1)


def test_verified_least_squares_start_is_returned_without_search(pendulum_verified):
    card, model, v = pendulum_verified
    assert v.start == "least squares" and v.iterations == 0 and len(v.history) == 1
    refined = approximate_card(card, model, heuristic_policy(card, model), refine_verified_ls=True)
    assert refined.verified and refined.iterations >= 1
    # the search keeps the best verified L_S, so it can only match or improve on the start
    assert refined.imitation_loss <= v.imitation_loss
