"""Engine options and fast paths of velm.reach: the polynomial range bounds, the relative cutoff of
``rescale=True``, the Jacobian lookahead, zero scales of point boxes and the reuse of the slope matrices
across steps with an unchanged controller."""

from __future__ import annotations

import logging
from fractions import Fraction

import numpy as np
import pytest

from velm.control import TimeVaryingLinear
from velm.reach import reach, reach_batch
from velm.bench.cases import benchmark_case, sample_initial, simulate
from velm.expr import symbol
from velm.reach import jit
from velm.reach.program import compile_program
from velm.reach.tm import basis

EPS = 1e-3


def _contained(boxes, traj):
    lo = boxes[:, None, :, 0]
    hi = boxes[:, None, :, 1]
    ok = (traj >= lo) & (traj <= hi)
    if not ok.all():
        t, p, i = np.argwhere(~ok)[0]
        raise AssertionError(f"state {traj[t, p]} at step {t} (point {p}, dim {i}) outside {boxes[t]}")


def _exact_poly(Bs, coef, z) -> Fraction:
    total = Fraction(0)
    zs = [Fraction(float(v)) for v in z]
    for c, e in zip(coef, Bs.exponents):
        term = Fraction(float(c))
        for zi, ei in zip(zs, e):
            term *= zi ** int(ei)
        total += term
    return total


def test_polynomial_bounds_enclose_exact_values():
    """(down, up, sum|c|) of the kernels: exact rational polynomial values at vertices and random points lie
    in [c0 - up(down), c0 + up(up)], sum|c| (rounded up) is an upper bound, and the range kernel encloses
    them (including tiny magnitudes, where underflow must stay covered)."""
    rng = np.random.default_rng(11)
    Bs = basis(3, 4)
    coef = rng.normal(size=(6, Bs.N)) / (1 + Bs.deg) ** 1.5
    coef[0, Bs.even] = np.abs(coef[0, Bs.even])  # one-signed even part: the bound is then attained at 0
    coef[1] *= 1e-300  # tiny magnitudes: underflow must stay covered
    lo, hi = jit.tm_range(coef[:, None, :], np.zeros((6, 1)), Bs.oddf, Bs.upf, Bs.eta)
    pts = np.concatenate([np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T,
                          np.zeros((1, 3)), rng.uniform(-1, 1, size=(20, 3))])
    for i in range(len(coef)):
        d, u, sa = (Fraction(float(Bs.up(v))) for v in jit._bounds3(coef[i], Bs.oddf))
        c0 = Fraction(float(coef[i, 0]))
        assert sa >= sum(abs(Fraction(float(c))) for c in coef[i])
        for z in pts:
            v = _exact_poly(Bs, coef[i], z)
            assert c0 - d <= v <= c0 + u
            assert Fraction(float(lo[i, 0])) <= v <= Fraction(float(hi[i, 0]))


def test_rescaled_cutoff_is_relative_to_each_output():
    """With ``rescale`` the cutoff sweeps each output's coefficients below cutoff * (its range magnitude): the
    same coefficient 1e-3 of x is kept in the output x (magnitude ~0.5) and swept from x + 1000 y (magnitude
    ~1000); without it both keep it. The swept mass goes into the remainder."""
    Bs = basis(2, 3)
    x, y = symbol("x"), symbol("y")
    prog = compile_program([x, x + 1000 * y], [x, y], linear_head=True)
    coef = np.zeros((1, 2, Bs.N))
    coef[0, 0, :4] = [1.0, 1e-3, 2e-6, 0.5]
    coef[0, 1, Bs.linear_index[1]] = 1.0
    rad = np.zeros((1, 2))
    args = (np.ascontiguousarray(coef[:, :1]), rad[:, :1], np.ascontiguousarray(coef[:, 1:]), rad[:, 1:])
    for rescale, kept in ((True, [True, False]), (False, [True, True])):
        oc, orad, *_ = jit.run_program(*jit.encode_program(prog), *args, *Bs.tables(), 1e-5, rescale)
        assert [oc[0, 0, 1] != 0.0, oc[0, 1, 1] != 0.0] == kept, rescale
        assert oc[0, 0, 2] == 0.0 and orad[0, 0] >= 2e-6  # 2e-6 is below both thresholds of output 0
        if not kept[1]:
            assert orad[0, 1] >= 1e-3
    oc, orad, *_ = jit.run_program(*jit.encode_program(prog), *args, *Bs.tables(), 1e-20, True)
    assert np.array_equal(oc[0, 0], coef[0, 0]) and orad[0, 0] < 1e-15  # nothing below the threshold


@pytest.mark.parametrize("name", ["cartpole", "lalo"])
def test_rescale_option_is_sound_and_changes_almost_nothing(name):
    """Flow*'s per-step normalisation (the default) only moves the cutoff to normalised units in a single-level
    engine: against the absolute cutoff the widths agree to 1e-3."""
    case = benchmark_case(name, eps=EPS)
    H = 60
    c = case.controller
    base = reach(case.model, c, case.init_box, H, spec=case.spec, rescale=False)
    res = reach_batch(case.model, c.K[None], c.b[None], c.low, c.high, case.init_box, H, spec=case.spec,
                      rescale=True)
    assert res.status[0] == "ok"
    rng = np.random.default_rng(5)
    traj = simulate(case.model, c, sample_initial(case.init_box, 3000, rng), H, noise="bang", rng=rng)
    _contained(res.boxes[0], traj)
    w0 = base.boxes[:, :, 1] - base.boxes[:, :, 0]
    w1 = res.boxes[0, :, :, 1] - res.boxes[0, :, :, 0]
    assert np.allclose(w1, w0, rtol=1e-3, atol=0)


def test_jacobian_lookahead_is_sound_and_saves_evaluations(caplog):
    case = benchmark_case("cartpole", eps=EPS)
    H = 80
    c = case.controller
    runs = {}
    for la in (0.0, 8.0):
        caplog.clear()
        with caplog.at_level(logging.DEBUG, logger="velm.reach.engine"):
            runs[la] = reach_batch(case.model, c.K[None], c.b[None], c.low, c.high, case.init_box, H,
                                   jac_lookahead=la)
        msg = [r.getMessage() for r in caplog.records if "Jacobian evaluations" in r.getMessage()]
        runs[la].n_jac = int(msg[0].split()[1])
    assert runs[8.0].n_jac < runs[0.0].n_jac
    rng = np.random.default_rng(9)
    traj = simulate(case.model, c, sample_initial(case.init_box, 3000, rng), H, noise="bang", rng=rng)
    for r in runs.values():
        assert r.status[0] == "ok"
        _contained(r.boxes[0], traj)


def test_point_initial_box_has_zero_scale_and_is_enclosed():
    case = benchmark_case("cartpole_move", eps=EPS)
    assert np.all(case.init_box[:, 0] == case.init_box[:, 1])
    H = 50
    res = reach(case.model, case.controller, case.init_box, H, keep_tms=True)
    assert res.status == "ok"
    assert np.all(res.tms[0].scale == 0.0)
    rng = np.random.default_rng(4)
    S0 = np.repeat(case.init_box[:, 0][None], 2000, axis=0)
    for noise in ("bang", "random"):
        _contained(res.boxes, simulate(case.model, case.controller, S0, H, noise=noise, rng=rng))


def test_slope_reuse_with_switching_gains_matches_fresh_slopes():
    """Gains that switch every 3 steps with a partly saturated action: reusing the slope matrices while the
    controller is unchanged gives the same sets as a sequence whose gains all differ (recomputed every
    step), up to rounding, and contains the simulated states."""
    case = benchmark_case("pendulum", eps=EPS)
    H = 45
    K0 = case.controller.K[0]
    gains = np.array([K0 * (1.0 + 0.25 * ((t // 3) % 2)) for t in range(H)])
    wiggle = gains * (1.0 + 1e-13 * (np.arange(H) % 2))[:, None, None]  # every step a different gain
    box = np.array([[-0.12, 0.12], [-0.1, 0.1]])
    low, high = -0.3, 0.3
    ctrl = TimeVaryingLinear(gains, np.zeros((H, 1)), low, high)
    # separate calls: the reuse decision is taken for the whole batch
    res = [reach_batch(case.model, k[None], np.zeros((1, H, 1)), low, high, box, H) for k in (gains, wiggle)]
    assert [r.status[0] for r in res] == ["ok", "ok"]
    rng = np.random.default_rng(3)
    S0 = sample_initial(box, 3000, rng)
    assert np.any(np.abs(ctrl.unclipped(S0, 0)) > high)  # saturation is active on part of the set
    _contained(res[0].boxes[0], simulate(case.model, ctrl, S0, H, noise="bang", rng=rng))
    w = [r.boxes[0, :, :, 1] - r.boxes[0, :, :, 0] for r in res]
    assert np.allclose(w[0], w[1], rtol=1e-6, atol=0)


def test_slope_reuse_on_a_linear_plant_follows_every_gain_change():
    """Constant Jacobian (linear plant), gains switching every 3 steps: the slope matrix Phi = A + B K_t must
    change exactly when K_t does. Checked against the exact reachable box (rational arithmetic)."""
    from velm.model import SymbolicModel

    eps = 2.0**-10
    model = SymbolicModel(["x", "v"], ["u"], ["x + v/8", "v + u/8"], eps=eps)
    H = 30
    K0 = np.array([[-1.0, -1.5]])
    gains = np.array([K0 * (1.0 + 0.75 * ((t // 3) % 2)) for t in range(H)])
    box = np.array([[-0.25, 0.25], [-0.125, 0.125]])
    res = reach_batch(model, gains[None], np.zeros((1, H, 1)), -np.inf, np.inf, box, H, remainder_queue=H)
    eighth = Fraction(1, 8)
    # x_{t+1} = M_t x_t + w_t with M_t = A + B K_t, all exact (gains are dyadic)
    mats = [[[Fraction(1), eighth], [eighth * Fraction(gains[t, 0, 0]), 1 + eighth * Fraction(gains[t, 0, 1])]]
            for t in range(H)]

    def mul(A, B):
        return [[sum(A[i][k] * B[k][j] for k in range(2)) for j in range(2)] for i in range(2)]

    r0 = [Fraction(1, 4), Fraction(1, 8)]
    prods = []  # prods[s] = M_{t-1} ... M_s for the current t
    P0 = [[Fraction(int(i == j)) for j in range(2)] for i in range(2)]
    for t in range(1, H + 1):
        P0 = mul(mats[t - 1], P0)
        prods = [mul(mats[t - 1], P) for P in prods] + [[[Fraction(int(i == j)) for j in range(2)] for i in range(2)]]
        for i in range(2):
            rad = sum(abs(P0[i][j]) * r0[j] for j in range(2))
            rad += sum(abs(P[i][j]) * Fraction(eps) for P in prods for j in range(2))
            lo, hi = res.boxes[0, t, i]
            assert Fraction(lo) <= -rad and Fraction(hi) >= rad, (t, i)
            assert hi - lo <= 2 * float(rad) * (1 + 1e-9) + 1e-12, (t, i)
