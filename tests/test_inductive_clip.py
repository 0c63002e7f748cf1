"""Inductive sweeps: shield boxes in modal coordinates for cards with state clipping, and the early stop.

The z-boxes are swept with the unclipped model; that stands for the clipped model only while every image box
lies inside the clip box (then clipping is the identity on every reachable state). These tests check that the
condition is enforced (a sweep or re-check that leaves the clip box is not accepted) and, end to end on the
obstacle card (state clip +-5), that shielded rollouts of the clipped learned model stay in the boxes.
"""

import numpy as np
import pytest

import velm.benchmarks as vb
from velm.control import DistillConfig, approximate_card, check_inductive, inductive_sweep
from velm.control.coords import closed_loop_matrix, modal_coordinates
from velm.control.lqr import dlqr, linearise
from velm.control.inductive import clip_excess, reach_options
from velm.control.policy import rollout
from velm.model import SymbolicModel
from velm.bench.shield import learned_model
from velm.spec import parse

H = 40


@pytest.fixture(scope="module")
def double_integrator():
    model = SymbolicModel(["x", "v"], ["u"], ["x + 0.1*v", "v + 0.1*u"], eps=[1e-3, 1e-3])
    K = np.broadcast_to(np.array([[-1.0, -1.5]]), (H, 1, 2)).copy()
    b = np.zeros((H, 1))
    init = np.array([[-0.1, 0.1], [-0.1, 0.1]])
    low, high = np.array([-5.0]), np.array([5.0])
    coords = modal_coordinates(closed_loop_matrix(model, K, b, init.mean(axis=1), low, high))
    assert not coords.identity
    return model, K, b, init, low, high, coords


def _sweep(problem, clip):
    model, K, b, init, low, high, coords = problem
    spec = parse("x <= 10", ["x", "v"])
    return inductive_sweep(model, K[None], b[None], low, high, init, spec, reach_options(state_clip=clip), coords)


def test_wide_clip_changes_nothing_and_tight_clip_is_a_violation(double_integrator):
    free = _sweep(double_integrator, None)
    assert free.ok[0] and free.loss[0] == 0.0
    wide = _sweep(double_integrator, (np.array([-10.0, -10.0]), np.array([10.0, 10.0])))
    np.testing.assert_array_equal(wide.boxes, free.boxes)
    assert wide.loss[0] == 0.0
    s_boxes = double_integrator[-1].to_s(free.boxes[0])
    v_max = float(np.max(s_boxes[1:, 1, 1]))
    tight = (np.array([-10.0, -0.5 * v_max]), np.array([10.0, 0.5 * v_max]))
    res = _sweep(double_integrator, tight)
    assert res.loss[0] > 0.0
    assert np.all(res.step_loss[0, 1:] >= clip_excess(s_boxes[1:], tight) - 1e-12)


def test_recheck_rejects_boxes_that_leave_the_clip_box(double_integrator):
    model, K, b, init, low, high, coords = double_integrator
    from velm.control import TimeVaryingLinear
    boxes = _sweep(double_integrator, None).boxes[0]
    ctrl_z = TimeVaryingLinear(coords.gains(K), b, low, high)
    ok, _ = check_inductive(model, ctrl_z, boxes, reach_options(), coords)
    assert ok
    wide = (np.array([-10.0, -10.0]), np.array([10.0, 10.0]))
    ok, _ = check_inductive(model, ctrl_z, boxes, reach_options(state_clip=wide), coords)
    assert ok
    s_boxes = coords.to_s(boxes)
    v_max = float(np.max(s_boxes[1:, 1, 1]))
    tight = (np.array([-10.0, -0.5 * v_max]), np.array([10.0, 0.5 * v_max]))
    ok, bad = check_inductive(model, ctrl_z, boxes, reach_options(state_clip=tight), coords)
    assert not ok and bad.size > 0


def test_clip_excess_is_zero_inside_and_positive_outside():
    clip = (np.array([-1.0, -2.0]), np.array([1.0, 2.0]))
    inside = np.array([[[-1.0, 1.0], [-2.0, 2.0]]])
    outside = np.array([[[-1.0, 1.0 + 1e-12], [-2.0, 2.0]], [[-3.0, 0.0], [np.nan, 0.0]]])
    assert clip_excess(inside, clip)[0] == 0.0
    ex = clip_excess(outside, clip)
    assert ex[0] > 0.0 and ex[1] == np.inf


def test_obstacle_modal_boxes_contain_clipped_rollouts():
    card = vb.card("obstacle")
    model = learned_model(card, seed=0)
    # a stiff LQR policy holding the origin: its box-by-box sweep in s blows up (the double integrator's wrapping),
    # so only modal coordinates verify it
    goal = np.zeros(4)
    A, B, _ = linearise(model, goal, np.zeros(2))
    Kg = dlqr(A, B, np.eye(4), np.eye(2))

    def policy(S):
        return np.clip(-(np.atleast_2d(S) - goal) @ Kg.T, card.action_low, card.action_high)

    res = approximate_card(card, model, policy, config=DistillConfig(max_iters=10))
    assert res.verified, getattr(res, "reason", "")
    assert not res.coords.identity
    clip = (np.asarray(card.state_clip_low, float), np.asarray(card.state_clip_high, float))
    assert np.all(clip_excess(res.s_boxes[1:], clip) == 0.0)
    rng = np.random.default_rng(1)
    init = np.stack([card.init_low, card.init_high], -1).astype(float)
    S0 = rng.uniform(init[:, 0], init[:, 1], size=(2000, model.n_state))
    noise = rng.choice([-1.0, 1.0], size=(card.horizon, len(S0), model.n_state)) * model.eps * (1 - 1e-9)
    c = res.coords

    def act(S, t):
        return res.controller_z(c.z_of(S), t)

    states, _ = rollout(model, act, S0, card.horizon, card.action_low, card.action_high, noise, clip)
    Z = c.z_of(states)
    tol = 1e-9 * (res.boxes[..., 1] - res.boxes[..., 0]) + 1e-12
    for t in range(card.horizon + 1):
        assert np.all(Z[t] >= res.boxes[t, :, 0] - tol[t]) and np.all(Z[t] <= res.boxes[t, :, 1] + tol[t]), t
    assert np.all(card.spec_obj().holds(states.reshape(-1, model.n_state)))


def test_early_stop_gives_the_same_verdict_as_the_full_sweep(double_integrator):
    model, K, b, init, low, high, coords = double_integrator
    spec = parse("x <= 0.3", ["x", "v"])    # violated after a few steps by some gains, not by others
    gains = np.stack([K, 0.2 * K, 3.0 * K, np.zeros_like(K)])
    bs = np.zeros((4,) + b.shape)
    bs[3] = 0.5                             # a constant push: leaves x <= 0.12 soon
    verdicts = []
    for c in (None, coords):
        full = inductive_sweep(model, gains, bs, low, high, init, spec, reach_options(), c)
        verdicts.append(full.loss == 0)
        fast = inductive_sweep(model, gains, bs, low, high, init, spec, reach_options(), c, stop_at_violation=True)
        assert ((full.loss == 0) == (fast.loss == 0)).all()
        assert np.all(fast.ok == (full.loss == 0))
        verified = np.flatnonzero(full.loss == 0)
        np.testing.assert_array_equal(fast.boxes[verified], full.boxes[verified])
        assert fast.reach_calls <= full.reach_calls
    both = np.concatenate(verdicts)
    assert both.any() and not both.all()
