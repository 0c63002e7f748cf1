"""Safe anchors and blends as the starting point of Algorithm 3 (velm.control.anchors, distill.anchored_start)."""

import numpy as np
import pytest

import velm.benchmarks as vb
from velm.control import DistillConfig, approximate_card
from velm.control.anchors import blend, fixed_point, lqr_anchors
from velm.shield import Shield
from velm.bench.shield import adversarial_policy, heuristic_policy, learned_model


def destabilising(S):
    """Positive feedback: pushes the pendulum away from upright (its LS fit is not verifiable)."""
    S = np.atleast_2d(S)
    return np.clip(4.0 * S[:, :1] + 0.5 * S[:, 1:2], -1.0, 1.0)


@pytest.fixture(scope="module")
def pendulum():
    card = vb.card("pendulum")
    return card, card.true_model(eps=1e-4)


def test_fixed_point_and_lqr_anchor_stabilise_the_linearisation(pendulum):
    card, model = pendulum
    s, u = fixed_point(model, np.array([0.05, 0.0]), np.zeros(1), card.action_low, card.action_high)
    assert np.allclose(model.predict(s[None], u[None])[0], s, atol=1e-10)
    K, b, info = lqr_anchors(model, [np.zeros(2)], card.action_low, card.action_high, 5, (0.1, 10.0), (1.0, 10.0))
    assert K.shape == (4, 5, 1, 2) and len(info) == 4
    from velm.control.lqr import linearise
    A, B, _ = linearise(model, np.zeros(2), np.zeros(1))
    for k in K[:, 0]:
        assert np.max(np.abs(np.linalg.eigvals(A + B @ k))) < 1.0
    cands, labels = blend(np.zeros(3), np.ones((2, 3)), (0.5, 1.0))
    assert labels[0] == (-1, 0.0) and len(cands) == 5 and np.allclose(cands[1], 0.5)


def test_anchor_repairs_an_unverifiable_least_squares_start(pendulum):
    card, model = pendulum
    plain = approximate_card(card, model, destabilising, anchors=False, max_iters=5)
    assert not plain.verified
    res = approximate_card(card, model, destabilising, max_iters=5)
    assert res.verified, res.reason
    assert res.start.startswith(("blend", "anchor", "time-switched")), res.start
    assert res.safety_loss == 0.0


def test_pure_anchors_left_out_of_the_ranked_budget_are_a_last_resort(pendulum):
    # no ranked check at all (anchor_checks=0) and no time-switched start: only the last resort can verify,
    # and it is a pure closed-loop anchor (not a constant action)
    card, model = pendulum
    res = approximate_card(card, model, destabilising, max_iters=3, anchor_checks=0, switch_fractions=(),
                           constant_anchors=False)
    assert res.verified, res.reason
    assert res.start.startswith("anchor LQR"), res.start
    assert res.start_stats["checked"] >= 1 and res.safety_loss == 0.0


@pytest.fixture(scope="module")
def acc_real_noise():
    card = vb.card("acc")
    model = learned_model(card, seed=0)
    return card, model, approximate_card(card, model, heuristic_policy(card, model))


def test_acc_with_its_real_noise_verifies(acc_real_noise):
    card, model, res = acc_real_noise
    assert model.eps[1] > 0.03  # the real lead-car noise, not a reduced variant
    assert res.verified, res.reason


@pytest.mark.parametrize("adversary", ["random", "unsafe"])
def test_anchored_acc_result_is_sound_lemma1(acc_real_noise, adversary):
    """1000 shielded rollouts in the learned model, noise uniform / bang-bang inside +-eps, adversarial pi_NN:
    no unsafe state and T s_t stays in the union of B_0..B_t."""
    card, model, v = acc_real_noise
    rng = np.random.default_rng(7)
    spec = card.spec_obj()
    shield = Shield(model, v, adversarial_policy(card, adversary, seed=1))
    S = rng.uniform(card.init_low, card.init_high, size=(1000, 2))
    eps = model.eps * (1 - 1e-9)
    for t in range(card.horizon):
        A, _ = shield.batch(S, t)
        W = np.concatenate([rng.uniform(-1, 1, size=(500, 2)), rng.choice([-1.0, 1.0], size=(500, 2))]) * eps
        S = model.predict(S, A) + W
        assert spec.holds(S).all(), f"unsafe state at step {t + 1}"
        Z = v.coords.z_of(S)
        lo, hi = v.boxes[: t + 2, :, 0], v.boxes[: t + 2, :, 1]
        tol = 1e-12 * (1 + np.abs(lo) + np.abs(hi))
        inside = np.any(np.all((Z[:, None] >= lo[None] - tol) & (Z[:, None] <= hi[None] + tol), axis=-1), axis=1)
        assert inside.all(), f"a state left the verified sets at step {t + 1}"
    assert shield.stats.model_outside == 0


def test_anchor_config_is_validated():
    from velm.errors import ConfigError
    with pytest.raises(ConfigError):
        DistillConfig(blend_ws=(0.0, 1.5))
    with pytest.raises(ConfigError):
        DistillConfig(anchor_r=(-1.0,))


def test_merged_modal_coordinates_are_better_conditioned_for_near_repeated_eigenvalues():
    from velm.control.coords import modal_coordinates
    V = np.array([[1.0, 1.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 1.0]])  # nearly parallel first two
    A = V @ np.diag([0.92, 0.93, 0.5]) @ np.linalg.inv(V)
    plain = modal_coordinates(A)
    merged = modal_coordinates(A, merge_gap=0.05)
    assert not merged.identity
    assert np.linalg.cond(merged.T) < np.linalg.cond(plain.T) / 5
    # still an exact change of coordinates: T and its exact inverse agree
    Tinv = np.array(merged.Tinv_exact.evalf(), dtype=float)
    assert np.allclose(Tinv @ merged.T, np.eye(3), atol=1e-12)


@pytest.mark.slow
def test_cartpole_anchor_repairs_a_random_policy():
    card = vb.card("cartpole")
    model = learned_model(card, seed=0)
    W = np.random.default_rng(0).normal(size=(1, 4))
    res = approximate_card(card, model, lambda S: np.tanh(S @ W.T), max_iters=0, rollouts=50)
    assert res.verified, res.reason


def test_last_resorts_are_checked_flowpipe_safe_first():
    from velm.control.distill import _last_resort_order
    FL = np.array([0.0, 5e-4, np.inf, 0.0, 0.22, 0.0])
    # pure anchors 1, 3; constant actions 4, 5, 0: flowpipe-safe ones first, pure before constant in each part
    assert _last_resort_order([1, 3], [4, 5, 0], FL) == [3, 5, 0, 1, 4]
    assert _last_resort_order([], [2], FL) == [2]
