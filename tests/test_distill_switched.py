"""Time-switched starts (theta_LS for t < t_s, then an LQR anchor) and load-independent distillation."""

import time
from dataclasses import replace

import numpy as np
import pytest

import velm.benchmarks as vb
import velm.control.distill as distill_mod
import velm.control.inductive as inductive_mod
from velm.control import approximate_card
from velm.control.anchors import switch_times, time_switched
from velm.control.distill import DistillConfig, SynthesisFailure, VerifiedController
from velm.errors import ConfigError


def drifting(S):
    """Mild positive feedback: the pendulum drifts out of |theta| <= 0.4 late in the episode, so the fit of
    this policy is safe for its first ~70 steps and unverifiable over the whole horizon."""
    S = np.atleast_2d(S)
    return np.clip(1.8 * S[:, :1], -1.0, 1.0)


@pytest.fixture(scope="module")
def pendulum():
    card = vb.card("pendulum")
    return card, card.true_model(eps=1e-4)


@pytest.fixture(scope="module")
def switched(pendulum):
    card, model = pendulum
    return approximate_card(card, model, drifting)


def test_switch_times_and_controllers():
    assert switch_times(100, 60, (1.0, 0.5)) == [60, 50, 30]
    assert switch_times(10, 50, (1.0, 0.1)) == [9, 5, 1]        # never past H - 1
    assert switch_times(100, 0, (1.0, 0.5)) == []                 # no safe box of the fit: no switch
    K_ls, b_ls = np.zeros((5, 1, 2)), np.zeros((5, 1))
    Ka, ba = np.ones((2, 5, 1, 2)), np.ones((2, 5, 1))
    K, b, labels = time_switched(K_ls, b_ls, Ka, ba, [3, 1])
    assert labels == [(3, 0), (3, 1), (1, 0), (1, 1)]
    assert np.all(K[0, :3] == 0) and np.all(K[0, 3:] == 1) and np.all(b[2, :1] == 0) and np.all(b[2, 1:] == 1)


def test_time_switched_start_verifies_where_the_fit_alone_fails(pendulum, switched):
    card, model = pendulum
    plain = approximate_card(card, model, drifting, anchors=False, max_iters=3)
    assert not plain.verified and plain.start == "least squares"
    res = switched
    assert res.verified, res.reason
    assert res.start.startswith("time-switched"), res.start
    # a tracking start verifies too (the mean rollout of the drifting policy stays at the centre of the
    # symmetric initial box), and loses by model share: the shield would let the policy play less in its tube
    shares = res.start_stats["model_shares"]
    assert shares.startswith("tracking LQR") and "; time-switched" in shares, shares
    t_s = res.start_stats["switch_time"]
    assert 1 < t_s < card.horizon
    # the controller IS the fit before the switch, and one constant LQR gain from it on
    assert np.allclose(res.controller.K[t_s:], res.controller.K[t_s]) and np.allclose(res.controller.b[t_s:],
                                                                                       res.controller.b[t_s])
    assert not np.allclose(res.controller.K[t_s - 1], res.controller.K[t_s])
    assert res.safety_loss == 0.0 and not res.time_capped


def test_time_switched_boxes_are_inductive_monte_carlo(pendulum, switched):
    """Points sampled in every box B_t (in the shield's coordinates), pushed through the controller and the
    model with noise in +-eps, land in B_{t+1}; rollouts from the initial box stay in the boxes."""
    card, model = pendulum
    res = switched
    rng = np.random.default_rng(1)
    T_inv = np.linalg.inv(res.coords.T)
    eps = np.asarray(model.eps, float)
    H = res.controller.horizon
    for t in range(H):
        lo, hi = res.boxes[t, :, 0], res.boxes[t, :, 1]
        z = rng.uniform(lo, hi, size=(400, len(lo)))
        z[:2] = np.where(np.arange(2)[:, None] == 0, lo, hi)           # the corners too
        s = z @ T_inv.T
        s2 = model.predict(s, res.controller(s, t)) + rng.uniform(-1, 1, size=s.shape) * eps
        z2 = s2 @ res.coords.T.T
        assert np.all(z2 >= res.boxes[t + 1, :, 0]) and np.all(z2 <= res.boxes[t + 1, :, 1]), t
    s = rng.uniform(card.init_low, card.init_high, size=(300, 2))
    for t in range(H):
        z = s @ res.coords.T.T
        assert np.all(z >= res.boxes[t, :, 0]) and np.all(z <= res.boxes[t, :, 1]), t
        assert np.all(np.abs(s[:, 0]) <= 0.4)
        s = model.predict(s, res.controller(s, t)) + rng.uniform(-1, 1, size=s.shape) * eps


def test_same_seed_same_controller_and_a_round_trip(pendulum, switched, tmp_path):
    card, model = pendulum
    again = approximate_card(card, model, drifting)
    assert again.start == switched.start and again.start_stats == switched.start_stats
    assert np.array_equal(again.controller.K, switched.controller.K)
    assert np.array_equal(again.boxes, switched.boxes)
    switched.save(tmp_path / "c.json")
    back = VerifiedController.load(tmp_path / "c.json")
    assert back.start == switched.start and back.start_stats == switched.start_stats and not back.time_capped
    # files written when ``start`` was a dict of statistics still load
    d = switched.to_dict()
    d["start"] = {"start": "least squares", "checked": 1}
    del d["start_stats"]
    old = VerifiedController.from_dict(d)
    assert old.start == "least squares" and old.start_stats == {"start": "least squares", "checked": 1}


def test_same_verdict_under_an_artificial_slowdown(pendulum, switched, monkeypatch):
    """Every reachability call made 5 ms slower (a busy machine: one-step calls of the sweeps take well under
    1 ms here, so the distillation runs several times slower): the same start, controller and boxes."""
    card, model = pendulum
    real = inductive_mod._reach_batch()

    def slow(*args, **kwargs):
        time.sleep(0.005)
        return real(*args, **kwargs)

    monkeypatch.setattr(inductive_mod, "_reach_batch", lambda: slow)
    real_flowpipe = distill_mod._Problem.flowpipe

    def slow_flowpipe(self, K, b):
        time.sleep(0.005)
        return real_flowpipe(self, K, b)

    monkeypatch.setattr(distill_mod._Problem, "flowpipe", slow_flowpipe)
    t0 = time.perf_counter()
    res = approximate_card(card, model, drifting)
    assert res.seconds > switched.seconds and time.perf_counter() - t0 > 1.0
    assert res.verified and res.start == switched.start and not res.time_capped
    assert np.array_equal(res.controller.K, switched.controller.K) and np.array_equal(res.boxes, switched.boxes)


def test_the_wall_clock_safety_net_is_reported(pendulum, monkeypatch):
    """A clock that jumps 1000 s per reading trips the safety net; the result says so."""
    card, model = pendulum
    now = [0.0]

    def fast_clock():
        now[0] += 1000.0
        return now[0]

    monkeypatch.setattr(distill_mod.time, "perf_counter", fast_clock)
    res = approximate_card(card, model, drifting, anchors=False, max_iters=50)
    assert isinstance(res, SynthesisFailure) and res.time_capped
    assert "safety net" in res.reason and res.iterations == 0
    assert SynthesisFailure.from_dict(res.to_dict()).time_capped


def test_bisection_moves_the_switch_later(pendulum, switched):
    """The refinement moves are real moves: without them the switch is at a grid time, never later."""
    card, model = pendulum
    grid = approximate_card(card, model, drifting, switch_refine=0)
    assert grid.verified and grid.start.startswith("time-switched")
    t_grid = grid.start_stats["switch_time"]
    assert t_grid in switch_times(card.horizon, grid.start_stats["ls_safe_prefix"], DistillConfig().switch_fractions)
    assert switched.start_stats["switch_time"] >= t_grid


def _linear(S):
    """A stabilising linear policy of the pendulum that stays inside the action bounds on the tube."""
    S = np.atleast_2d(S)
    return np.clip(-0.6 * S[:, :1] - 0.5 * S[:, 1:2], -1.0, 1.0)


def test_model_share_ranks_a_tube_by_how_much_of_the_network_it_accepts(pendulum):
    """The (unsound, ranking-only) model share: 1 for a widened tube of the network's own linear fit, lower
    for the same controller's tube from X_0 alone with a network that acts 0.05 away from it."""
    card, model = pendulum
    res = approximate_card(card, model, _linear, widen=(0.2,))
    assert res.verified and res.start_stats["widened"] == 0.2
    cfg = DistillConfig.for_benchmark("pendulum")
    prob = distill_mod._Problem(model, _linear, card.spec_obj(), card.init_box, card.horizon, card.action_low,
                                card.action_high, cfg, None)
    prob.ls_init()
    cand = distill_mod.Candidate(res.controller.K, res.controller.b, res.imitation_loss, res.boxes,
                                 res.box_loss, res.coords, None, None)
    assert prob.model_share(cand) == 1.0
    thin = approximate_card(card, model, _linear, widen=())
    shifted = distill_mod._Problem(model, lambda S: _linear(S) + 0.05, card.spec_obj(), card.init_box,
                                   card.horizon, card.action_low, card.action_high, cfg, None)
    thin_cand = replace(cand, boxes=thin.boxes, step_loss=thin.box_loss, coords=thin.coords)
    assert 0.0 <= shifted.model_share(thin_cand) < 0.5


def test_earlier_switches_are_kept_only_for_a_larger_model_share_and_stay_verified(pendulum, switched):
    card, model = pendulum
    res = switched
    share = res.start_stats["model_share"]
    assert 0.0 <= share <= 1.0
    fixed = approximate_card(card, model, drifting, switch_widen_checks=0)
    assert fixed.verified and share >= fixed.start_stats["model_share"]
    with pytest.raises(ConfigError, match="switch_widen_checks"):
        DistillConfig(switch_widen_checks=-1)
    # whatever switch is kept, its boxes pass the independent inductive check
    opts = DistillConfig.for_benchmark("pendulum").reach_kwargs(None)
    ok, bad_steps = inductive_mod.check_inductive(model, res.controller_z, res.boxes, opts, res.coords)
    assert ok and bad_steps.size == 0
