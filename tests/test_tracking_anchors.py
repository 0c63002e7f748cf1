"""Tracking starts of Algorithm 3: time-varying LQR about the network's mean model rollout
(velm.control.anchors.tracking_anchors, distill.tracking_start), and the soundness of the tubes they give."""

import numpy as np
import pytest
from lemma1_tools import noisy_model_step
from policy_tools import pushed_swing

import velm.benchmarks as vb
from velm.bench.shield import adversarial_policy
from velm.control import DistillConfig, approximate_card
from velm.control.anchors import tracking_anchors
from velm.control.lqr import linearise, trajectory_jacobians
from velm.control.policy import rollout
from velm.errors import ConfigError
from velm.shield import Shield


def toward_goal(S):
    """A saturating (nonlinear) policy of the planar benchmarks: accelerate toward (3, 3), damp the speed."""
    S = np.atleast_2d(S)
    return np.tanh(2.0 * (3.0 - S[:, :2]) - 2.5 * S[:, 2:4])


def nominal(card, model, policy, H):
    low, high = np.asarray(card.action_low, float), np.asarray(card.action_high, float)
    x0 = np.stack([card.init_low, card.init_high], axis=-1).mean(axis=1)
    S, U = rollout(model, lambda S, t: np.clip(policy(S), low, high), x0[None], H, low, high)
    return S[:, 0], U[:, 0], low, high


def test_trajectory_jacobians_match_the_exact_linearisation():
    card = vb.card("pendulum")
    model = card.true_model(eps=0.0)
    X = np.array([[0.3, -0.2], [-0.1, 0.5], [1.2, 0.0]])
    U = np.array([[0.4], [-0.7], [0.0]])
    A, B = trajectory_jacobians(model, X, U)
    for t in range(len(X)):
        A_exact, B_exact, _ = linearise(model, X[t], U[t])
        assert np.allclose(A[t], A_exact, atol=1e-7) and np.allclose(B[t], B_exact, atol=1e-7)


def test_tracking_controller_plays_the_network_along_its_rollout_and_pulls_back_toward_it():
    card = vb.card("road_2d")
    model = card.true_model(eps=0.0)
    H = 120
    X, U, low, high = nominal(card, model, toward_goal, H)
    K, b, infos = tracking_anchors(model, X[:H], U, (0.1, 10.0), (1.0, 10.0))
    assert K.shape == (4, H, 2, 4) and b.shape == (4, H, 2) and all(i["tracking"] for i in infos)
    off = X[:1] + np.array([[0.3, -0.3, 0.2, 0.1]])              # a start off the rollout
    S_open, _ = rollout(model, lambda S, t: np.broadcast_to(U[t], S.shape[:-1] + U.shape[1:]), off, H, low, high)
    open_gap = np.abs(S_open[-1, 0] - X[-1]).max()
    for k in range(len(K)):
        def act(S, t):
            return S @ K[k, t].T + b[k, t]
        S, A = rollout(model, act, X[:1], H, low, high)
        assert np.allclose(S[:, 0], X, atol=1e-9) and np.allclose(A[:, 0], U, atol=1e-9)
        # off the rollout, the feedback pulls the state back toward it (replaying the actions does not)
        S_off, _ = rollout(model, act, off, H, low, high)
        gap = np.abs(S_off[-1, 0] - X[-1]).max()
        assert gap < open_gap, (infos[k], gap, open_gap)
        if infos[k]["r"] == 0.1 and infos[k]["rho"] == 1.0:
            assert gap < 0.5 * 0.3, gap


def test_no_tracking_anchor_from_a_rollout_that_is_not_finite():
    card = vb.card("pendulum")
    model = card.true_model(eps=0.0)
    X = np.array([[0.0, np.nan], [0.1, 0.0]])
    K, b, infos = tracking_anchors(model, X, np.zeros((2, 1)), (1.0,))
    assert K.shape == (0, 2, 1, 2) and infos == []


@pytest.fixture(scope="module")
def road():
    card = vb.card("road_2d")
    model = card.true_model(eps=1e-4)
    res = approximate_card(card, model, toward_goal, max_iters=3)
    return card, model, res


def test_tracking_start_verifies_where_the_fit_does_not(road):
    card, model, res = road
    assert res.verified and res.start.startswith("tracking LQR"), res.start
    assert res.start_stats["tracking"] >= 1 and res.safety_loss == 0.0
    without = approximate_card(card, model, toward_goal, max_iters=3, tracking_r=())
    assert without.verified and not without.start.startswith("tracking")
    assert res.imitation_loss < 0.2 * without.imitation_loss, (res.imitation_loss, without.imitation_loss)


@pytest.mark.parametrize("adversary", ["random", "unsafe"])
def test_a_tracking_tube_keeps_lemma_1(road, adversary):
    """1000 shielded rollouts on the model, noise inside +-eps (half uniform, half bang-bang), an adversarial
    proposal policy: every state stays safe and inside a box B_i, i <= t + E (E: the steps past the episode
    horizon the tube was extended by), of the tracking tube (Lemma 1)."""
    card, model, res = road
    clip = (np.asarray(card.state_clip_low, float), np.asarray(card.state_clip_high, float))
    shield = Shield(model, [res], adversarial_policy(card, adversary, seed=3), state_clip=clip,
                    horizon=card.horizon)
    rng = np.random.default_rng(sum(map(ord, adversary)))
    spec, E = card.spec_obj(), res.controller.horizon - card.horizon
    S = rng.uniform(card.init_low, card.init_high, size=(1000, model.n_state))
    for t in range(card.horizon):
        A, _ = shield.batch(S, t)
        S = noisy_model_step(model, S, A, rng, clip)
        assert np.all(spec.holds(S)), f"unsafe state at step {t + 1}"
        Z = res.coords.z_of(S)
        top = len(res.boxes) - 1 if res.wrap is not None else t + 1 + E
        lo, hi = res.boxes[:top + 1, :, 0], res.boxes[:top + 1, :, 1]
        tol = 1e-12 * (1 + np.abs(lo) + np.abs(hi))
        inside = np.any(np.all((Z[:, None] >= lo[None] - tol) & (Z[:, None] <= hi[None] + tol), axis=-1), axis=1)
        assert inside.all(), f"a state left the tube at step {t + 1}"
    st = shield.stats
    assert st.model_outside == 0 and st.unproven_fallbacks == 0 and st.interventions > 0


def test_a_verified_fit_and_a_verified_tracking_start_are_compared_by_model_share():
    """cartpole_swing from its point X_0 with a pushed heuristic: the fit verifies and so does a tracking
    start; the one a shield would let the policy use more is kept (here the tracking start), and without
    tracking starts the fit is."""
    card, model, pushed = pushed_swing()
    res = approximate_card(card, model, pushed, widen=())
    assert res.verified and res.start.startswith("tracking LQR"), res.start
    fit_part, tracking_part = res.start_stats["model_shares"].split("; ")
    assert fit_part.startswith("least squares: ") and tracking_part.startswith("tracking LQR")
    assert float(tracking_part.rsplit(": ", 1)[1]) > float(fit_part.rsplit(": ", 1)[1])
    plain = approximate_card(card, model, pushed, widen=(), tracking_r=())
    assert plain.verified and plain.start == "least squares"


def test_tracking_config_is_validated():
    with pytest.raises(ConfigError, match="tracking_r"):
        DistillConfig(tracking_r=(-1.0,))
    with pytest.raises(ConfigError, match="tracking_checks"):
        DistillConfig(tracking_checks=-1)
