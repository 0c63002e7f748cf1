"""Closed-loop reachability: Monte-Carlo containment on the ten benchmarks, an exact linear (zonotope)
oracle, statuses, batching, splitting, clipping and saturation."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from velm.benchmarks import names as benchmark_names
from velm.control import TimeVaryingLinear
from velm.control.lqr import dlqr, linearise, lqr_controller
from velm.model import SymbolicModel
from velm.reach import reach, reach_batch, split_box
from velm.bench.cases import benchmark_case, sample_initial, simulate
from velm.spec import parse as parse_spec

ALL = list(benchmark_names())
EPS = 1e-3


def _check_contained(res_boxes, traj, atom_upper=None, spec=None):
    """Every simulated state inside its step's box, and every atom's g below its bound."""
    lo = res_boxes[:, None, :, 0]
    hi = res_boxes[:, None, :, 1]
    inside = (traj >= lo) & (traj <= hi)
    if not inside.all():
        t, p, i = np.argwhere(~inside)[0]
        raise AssertionError(f"state {traj[t, p]} at step {t} (point {p}, dim {i}) outside {res_boxes[t]}")
    if atom_upper is not None:
        g = spec.g_values(traj)  # (H+1, P, n_atoms)
        ok = g <= atom_upper[:, None, :]
        if not ok.all():
            t, p, a = np.argwhere(~ok)[0]
            raise AssertionError(f"atom {a} value {g[t, p, a]} above its bound {atom_upper[t, a]} at step {t}")


def _mc(case, horizon, n_points, noise, seed=0):
    rng = np.random.default_rng(seed)
    S0 = sample_initial(case.init_box, n_points, rng)
    return simulate(case.model, case.controller, S0, horizon, noise=noise, state_clip=case.state_clip, rng=rng)


# ------------------------------------------------------------------ Monte-Carlo containment
@pytest.mark.parametrize("name", ALL)
def test_mc_containment_all_benchmarks(name):
    case = benchmark_case(name, eps=EPS)
    H = min(case.horizon, 100)
    res = reach(case.model, case.controller, case.init_box, H, spec=case.spec, state_clip=case.state_clip)
    assert res.status == "ok", res.status
    for noise in ("random", "bang"):
        traj = _mc(case, H, 10_000, noise, seed=1)
        _check_contained(res.boxes, traj, res.atom_upper, case.spec)


@pytest.mark.parametrize("name", ["pendulum", "acc", "obstacle"])
def test_mc_containment_1e4_points_full_horizon(name):
    case = benchmark_case(name, eps=EPS)
    H = case.horizon
    res = reach(case.model, case.controller, case.init_box, H, spec=case.spec, state_clip=case.state_clip)
    assert res.status == "ok"
    traj = _mc(case, H, 10_000, "bang", seed=2)
    assert traj.shape[1] >= 10_000
    _check_contained(res.boxes, traj, res.atom_upper, case.spec)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("eps", [0.0, EPS, 1e-2])
def test_mc_containment_full_horizon(name, eps):
    case = benchmark_case(name, eps=eps)
    res = reach(case.model, case.controller, case.init_box, case.horizon, spec=case.spec,
                state_clip=case.state_clip)
    # at eps = 1e-2 four benchmarks diverge (docs/soundness.md §6a): the steps before the failure still claim
    T = case.horizon if res.status == "ok" or eps <= 1e-3 else res.failed_step - 1
    if T == case.horizon:
        assert res.status == "ok"
    for noise in (("random", "bang") if eps else ("none",)):
        traj = _mc(case, case.horizon, 10_000, noise, seed=3)
        _check_contained(res.boxes[:T + 1], traj[:T + 1], res.atom_upper[:T + 1], case.spec)


def test_tightness_without_noise():
    """With eps = 0 the enclosure is within 10 % of the Monte-Carlo hull at the final step."""
    for name, H in (("pendulum", 100), ("cartpole", 100)):
        case = benchmark_case(name, eps=0.0)
        res = reach(case.model, case.controller, case.init_box, H)
        traj = _mc(case, H, 4000, "none")
        w_mc = traj[-1].max(axis=0) - traj[-1].min(axis=0)
        w = res.boxes[-1, :, 1] - res.boxes[-1, :, 0]
        assert np.all(w >= w_mc) and np.all(w <= 1.1 * w_mc), (name, w / w_mc)


# ------------------------------------------------------------------ exact linear oracle (zonotope)
def _exact_hulls(M, d, c0, r0, eps, H):
    n = len(c0)
    powers = [[[Fraction(int(i == j)) for j in range(n)] for i in range(n)]]
    for _ in range(H):
        P = powers[-1]
        powers.append([[sum(M[i][k] * P[k][j] for k in range(n)) for j in range(n)] for i in range(n)])
    hulls, centre = [], list(c0)
    for t in range(H + 1):
        Mt = powers[t]
        rad = []
        for i in range(n):
            r = sum(abs(Mt[i][j]) * r0[j] for j in range(n))
            r += sum(abs(powers[s][i][j]) * eps[j] for s in range(t) for j in range(n))
            rad.append(r)
        hulls.append([(centre[i] - rad[i], centre[i] + rad[i]) for i in range(n)])
        centre = [sum(M[i][j] * centre[j] for j in range(n)) + d[i] for i in range(n)]
    return hulls, powers


@pytest.mark.parametrize("order,queue", [(1, 1000), (4, 1000), (4, 7)])
def test_linear_system_matches_exact_zonotope(order, queue):
    H = 60
    eps = 2.0**-10
    model = SymbolicModel(["x", "v"], ["u"], ["x + 0.1*v", "v + 0.1*u"], eps=eps)
    K = np.array([[-0.5, -1.0]])
    ctrl = TimeVaryingLinear.constant(K, H, -np.inf, np.inf, b=[0.25])
    box = np.array([[-0.3, 0.1], [0.2, 0.25]])
    spec = parse_spec("x + v <= 10", ["x", "v"])
    res = reach(model, ctrl, box, H, order=order, remainder_queue=queue, spec=spec)
    assert res.status == "ok"
    tenth = Fraction(1, 10)
    M = [[Fraction(1), tenth], [tenth * Fraction(-1, 2), 1 + tenth * Fraction(-1)]]
    d = [Fraction(0), tenth * Fraction(1, 4)]
    c0 = [(Fraction(box[i, 0]) + Fraction(box[i, 1])) / 2 for i in range(2)]
    r0 = [(Fraction(box[i, 1]) - Fraction(box[i, 0])) / 2 for i in range(2)]
    E = [Fraction(eps)] * 2
    hulls, powers = _exact_hulls(M, d, c0, r0, E, H)
    for t in range(H + 1):
        for i in range(2):
            lo, hi = hulls[t][i]
            assert Fraction(res.boxes[t, i, 0]) <= lo and Fraction(res.boxes[t, i, 1]) >= hi, (t, i)
            if queue >= H:  # no queue collapse: the enclosure is the exact hull up to rounding
                assert res.boxes[t, i, 1] - res.boxes[t, i, 0] <= float(hi - lo) * (1 + 1e-9) + 1e-12, (t, i)
    # the linear atom x + v is bounded on the Taylor model (support function), not through the box
    a = [Fraction(1), Fraction(1)]
    for t in (10, 30, H):
        centre = sum(a[i] * (hulls[t][i][0] + hulls[t][i][1]) / 2 for i in range(2))
        Mt = powers[t]
        h = centre + sum(abs(sum(a[i] * Mt[i][j] for i in range(2))) * r0[j] for j in range(2))
        h += sum(abs(sum(a[i] * powers[s][i][j] for i in range(2))) * E[j] for s in range(t) for j in range(2))
        upper = res.atom_upper[t, 0] + 10  # g = x + v - 10
        assert Fraction(upper) >= h
        box_upper = res.boxes[t, 0, 1] + res.boxes[t, 1, 1]
        if queue >= H:
            assert upper <= float(h) + 1e-9
            assert upper < box_upper - 1e-6  # strictly tighter than bounding through the box


# ------------------------------------------------------------------ statuses
def test_status_denominator_may_vanish():
    model = SymbolicModel(["x"], ["u"], ["x - 0.1 + 0.001/x + 0*u"], eps=1e-4)
    ctrl = TimeVaryingLinear.constant(np.zeros((1, 1)), 20, -1, 1)
    spec = parse_spec("x <= 10", ["x"])
    res = reach(model, ctrl, np.array([[0.45, 0.55]]), 20, spec=spec)
    assert res.status == "denominator may vanish"
    assert res.failed_step is not None and 3 <= res.failed_step <= 7
    assert np.all(np.isinf(res.boxes[res.failed_step:]))
    assert np.all(np.isfinite(res.boxes[: res.failed_step]))
    assert res.loss == np.inf


def test_status_diverged():
    model = SymbolicModel(["x", "y"], ["u"], ["2*x + u", "1.5*y + x"], eps=0.0)
    ctrl = TimeVaryingLinear.constant(np.zeros((1, 2)), 100, -1, 1)
    res = reach(model, ctrl, np.array([[0.9, 1.1], [0.0, 0.1]]), 100)
    assert res.status == "diverged"
    assert 20 <= res.failed_step <= 40
    assert np.all(np.isinf(res.boxes[res.failed_step:]))


def test_batch_element_failure_does_not_spoil_others():
    model = SymbolicModel(["x"], ["u"], ["1.5*x + u"], eps=1e-3)
    K = np.stack([np.full((30, 1, 1), -1.0), np.zeros((30, 1, 1))])  # stable, unstable
    res = reach_batch(model, K, np.zeros((2, 30, 1)), -np.inf, np.inf, np.array([[0.5, 1.0]]), 30, divergence=1e3)
    assert res.status == ["ok", "diverged"]
    assert np.all(np.isfinite(res.boxes[0]))


# ------------------------------------------------------------------ batching, splitting, options
def test_batch_equals_single_calls_and_contains_mc():
    case = benchmark_case("cartpole", eps=EPS)
    H = 50
    rng = np.random.default_rng(4)
    base = case.controller
    Ks = base.K[None, :H] * (1 + 0.05 * rng.normal(size=(21, 1, 1, 4)))
    bs = np.zeros((21, H, 1))
    res = reach_batch(case.model, Ks, bs, base.low, base.high, case.init_box, H, spec=case.spec)
    assert res.boxes.shape == (21, H + 1, 4, 2) and res.step_loss.shape == (21, H + 1)
    for i in (0, 7, 20):
        ctrl = TimeVaryingLinear(Ks[i], bs[i], base.low, base.high)
        single = reach(case.model, ctrl, case.init_box, H, spec=case.spec)
        # batch elements share the Jacobian-reuse region and the intrinsic expansion order, so the boxes agree
        # closely but not bit for bit; both are checked for soundness
        assert np.allclose(single.boxes, res.boxes[i], rtol=1e-3, atol=1e-9)
        S0 = sample_initial(case.init_box, 500, rng)
        traj = simulate(case.model, ctrl, S0, H, noise="bang", rng=rng)
        _check_contained(res.boxes[i], traj, res.atom_upper[i], case.spec)
        _check_contained(single.boxes, traj, single.atom_upper, case.spec)


def test_sub_boxes_over_the_batch_axis_and_split_option():
    case = benchmark_case("pendulum", eps=EPS)
    parts = split_box(case.init_box, 2)
    assert parts.shape == (4, 2, 2)
    assert np.allclose(parts[:, :, 0].min(0), case.init_box[:, 0]) and np.allclose(parts[:, :, 1].max(0), case.init_box[:, 1])
    H = 60
    K = case.controller.K[None]
    b = case.controller.b[None]
    res = reach_batch(case.model, K, b, case.controller.low, case.controller.high, parts, H)
    rng = np.random.default_rng(5)
    for i in range(4):
        traj = simulate(case.model, case.controller, sample_initial(parts[i], 500, rng), H, noise="bang", rng=rng)
        _check_contained(res.boxes[i], traj)
    # a spec that is inconclusive on the whole box triggers splitting
    spec = parse_spec("abs(theta) <= 0.0102", ["theta", "omega"])
    whole = reach(case.model, case.controller, case.init_box, 5, spec=spec)
    split = reach(case.model, case.controller, case.init_box, 5, spec=spec, split=3)
    assert whole.loss > 0 and split.parts == 9
    traj = _mc(case, 5, 3000, "bang")
    _check_contained(split.boxes, traj, split.atom_upper, spec)
    assert split.loss <= whole.loss + 1e-12


def test_state_clip_active_is_sound():
    case = benchmark_case("obstacle", eps=EPS)
    clip = (np.full(4, -0.06), np.full(4, 0.06))
    H = 40
    res = reach(case.model, case.controller, case.init_box, H, state_clip=clip)
    assert res.status == "ok"
    rng = np.random.default_rng(6)
    traj = simulate(case.model, case.controller, sample_initial(case.init_box, 3000, rng), H, noise="bang",
                    state_clip=clip, rng=rng)
    _check_contained(res.boxes, traj)
    assert np.all(res.boxes[1:, :, 0] >= -0.06 - 1e-12) and np.all(res.boxes[1:, :, 1] <= 0.06 + 1e-12)


def test_saturated_controller_is_sound():
    case = benchmark_case("pendulum", eps=EPS)
    ctrl = lqr_controller(case.model, [0, 0], [0], 60, R=np.array([[1e-3]]), low=-1, high=1)
    box = np.array([[-0.15, 0.15], [-0.2, 0.2]])
    res = reach(case.model, ctrl, box, 60)
    assert res.status == "ok"
    rng = np.random.default_rng(7)
    S0 = sample_initial(box, 4000, rng)
    assert np.any(np.abs(ctrl.unclipped(S0, 0)) > 1)  # the saturation is active on part of the set
    traj = simulate(case.model, ctrl, S0, 60, noise="bang", rng=rng)
    _check_contained(res.boxes, traj)


def test_time_offset_and_kept_taylor_models():
    case = benchmark_case("pendulum", eps=EPS)
    H = 30
    rng = np.random.default_rng(8)
    K = case.controller.K[:1] * (1 + 0.3 * np.sin(np.arange(60))[:, None, None])
    ctrl = TimeVaryingLinear(K, np.zeros((60, 1)), -1, 1)
    res = reach(case.model, ctrl, case.init_box, H, t0=10, keep_tms=True)
    S0 = sample_initial(case.init_box, 1000, rng)
    traj = simulate(case.model, ctrl, S0, H, noise="bang", rng=rng, t0=10)
    _check_contained(res.boxes, traj)
    # the kept TMs: x_t - p_t(z) lies in [-rad_t, rad_t] for x_0 = center + scale * z
    from kernel_tm import eval_poly
    from velm.reach.tm import basis

    Bs = basis(2, 4)
    tm0 = res.tms[0]
    z = (S0 - tm0.center) / tm0.scale
    for t in (1, 10, H):
        tm = res.tms[t]
        for i in range(2):
            p = eval_poly(Bs, tm.coef[i], z)
            slack = 1e-12 * (1 + np.abs(tm.coef[i]).sum())
            assert np.all(np.abs(traj[t, :, i] - p) <= tm.rad[i] + slack), (t, i)


# ------------------------------------------------------------------ LQR
@pytest.mark.parametrize("name", ["pendulum", "cartpole", "lalo", "acc"])
def test_lqr_stabilises_linearisation(name):
    case = benchmark_case(name)
    A, B, _ = linearise(case.model, case.init_box.mean(axis=1) if name == "acc" else _eq(case), np.zeros(1))
    Kg = -case.controller.K[0]
    assert np.max(np.abs(np.linalg.eigvals(A - B @ Kg))) < 1.0
    K2 = dlqr(A, B, np.eye(A.shape[0]), np.eye(B.shape[1]))
    assert np.allclose(K2, Kg)


def _eq(case):
    from velm.bench.cases import equilibrium

    return equilibrium(case.model, case.init_box.mean(axis=1), np.zeros(case.model.n_action))


def test_partly_saturated_controller_propagates_remainder_soundly():
    """Mixed saturation over the set: the remainder must be carried with slope [0, 1], not 1.

    Saturated trajectories amplify the noise by 1.05 per step, unsaturated ones damp it by 0.55; constant
    +eps / -eps noise realises the amplification."""
    eps = 2e-3
    model = SymbolicModel(["x"], ["u"], ["1.05*x + u"], eps=eps)
    H = 30
    ctrl = TimeVaryingLinear.constant(np.array([[-0.5]]), H, -0.02, 0.02)
    box = np.array([[0.02, 0.3]])
    res = reach(model, ctrl, box, H)
    assert res.status == "ok"
    S0 = np.linspace(0.02, 0.3, 2001)[:, None]
    for sign in (1.0, -1.0, 0.0):
        S = S0.copy()
        traj = [S]
        for t in range(H):
            S = model.predict(S, ctrl(S, t)) + sign * eps
            traj.append(S)
        _check_contained(res.boxes, np.array(traj))


def test_linear_atom_with_inexact_decimal_coefficients():
    """Atom coefficients such as 0.1 are not doubles: the bound must still cover the exact support value."""
    H = 30
    eps = 2.0**-10
    model = SymbolicModel(["x", "v"], ["u"], ["x + 0.1*v", "v + 0.1*u"], eps=eps)
    ctrl = TimeVaryingLinear.constant(np.array([[-0.5, -1.0]]), H, -np.inf, np.inf)
    box = np.array([[-0.3, 0.1], [0.2, 0.25]])
    spec = parse_spec("0.1*x + 0.3*v <= 0.7", ["x", "v"])
    res = reach(model, ctrl, box, H, order=1, remainder_queue=1000, spec=spec)
    tenth = Fraction(1, 10)
    M = [[Fraction(1), tenth], [-tenth / 2, 1 - tenth]]
    c0 = [(Fraction(box[i, 0]) + Fraction(box[i, 1])) / 2 for i in range(2)]
    r0 = [(Fraction(box[i, 1]) - Fraction(box[i, 0])) / 2 for i in range(2)]
    _, powers = _exact_hulls(M, [Fraction(0)] * 2, c0, r0, [Fraction(eps)] * 2, H)
    a = [Fraction(1, 10), Fraction(3, 10)]
    for t in (1, 10, H):
        Mt = powers[t]
        centre = sum(a[i] * sum(Mt[i][j] * c0[j] for j in range(2)) for i in range(2))
        h = centre + sum(abs(sum(a[i] * Mt[i][j] for i in range(2))) * r0[j] for j in range(2))
        h += sum(abs(sum(a[i] * powers[s][i][j] for i in range(2))) * Fraction(eps) for s in range(t) for j in range(2))
        exact_g_max = h - Fraction(7, 10)
        assert Fraction(res.atom_upper[t, 0]) >= exact_g_max
        assert res.atom_upper[t, 0] <= float(exact_g_max) + 1e-9
