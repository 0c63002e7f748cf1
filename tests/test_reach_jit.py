"""The compiled kernels of velm.reach.jit: every output encloses the exact (arb, 200 bits) value, every
remainder is at least the numpy reference's value of the same error terms (one-sided), and the engine's
result for a batch element does not depend on the rest of its batch."""

from __future__ import annotations

import math

import numpy as np
import pytest

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from arb_oracle import arb_eval, poly_arb as _poly_arb  # noqa: E402

from velm.expr import parse_arith, symbol  # noqa: E402
from reference_tm import reference_basis, run_interval, run_tm_stacked  # noqa: E402
from velm.reach import compile_model, jit, reach_batch  # noqa: E402
from velm.bench.cases import benchmark_case, sample_initial, simulate  # noqa: E402
from velm.reach.program import compile_program  # noqa: E402
from velm.reach.tm import basis  # noqa: E402
from velm.interval import Interval  # noqa: E402

ctx.prec = 200

BENCHMARKS = ["pendulum", "acc", "obstacle", "obstacle_mid", "road_2d", "car_racing", "cartpole", "cartpole_move",
              "cartpole_swing", "lalo"]


def _within(Bs, coef: np.ndarray, rad: float, z: np.ndarray, exact: arb) -> bool:
    """Is exact - p(z) certainly not outside [-rad, rad]?"""
    d = exact - _poly_arb(Bs, coef, z)
    r = arb(float(rad))
    return not (d > r or d < -r)


# every op of the TM machine: sin and cos of one argument (paired), exp, 1/x, even and odd powers,
# products, scaled terms, constants; the linear parts go to the exact-rational head
PROGRAMS = [
    ("x + 0.02*y + 0.1", "y + 0.05*(9.81*sin(x) + u) - 0.001*x*y", "0.5*u - cos(x)**2/3"),
    ("x*exp(-y/2) + u**3", "1/(2 + y*x/3) - sin(x)*cos(x) + 0.7", "y**4/5 - 2*x**2*u + 3"),
    ("sin(3*x + u)", "cos(y - x/2)*exp(u/4)", "(4/3 - cos(x)**2/11)**(-1)*sin(x)"),
]


def _run_both(prog, Bs, coef, rad, cutoff=1e-10, rescale=False):
    """The kernel on the batch, and the reference (no rounding allowance) element by element."""
    n = coef.shape[1] - 1
    pc, uc = np.ascontiguousarray(coef[:, :n]), np.ascontiguousarray(coef[:, n:])
    pr, ur = np.ascontiguousarray(rad[:, :n]), np.ascontiguousarray(rad[:, n:])
    jc, jr, jbad, jlo, jhi = jit.run_program(*jit.encode_program(prog), pc, pr, uc, ur, *Bs.tables(), cutoff, rescale)
    R = reference_basis(Bs.n, Bs.k)
    refs = [run_tm_stacked(prog, R, coef[s:s + 1], rad[s:s + 1]) for s in range(coef.shape[0])]
    nc, nr_, nbad = (np.concatenate([r[i] for r in refs]) for i in range(3))
    return (jc, jr, jbad, jlo, jhi), (nc, nr_, nbad)


@pytest.mark.parametrize("which", range(len(PROGRAMS)))
@pytest.mark.parametrize("n,k,width", [(2, 4, 0.05), (3, 3, 0.3), (3, 5, 0.02), (2, 4, 0.6)])
def test_run_program_encloses_arb_and_bounds_the_reference(which, n, k, width):
    """Inputs with remainders, narrow (reduced expansion orders) and wide (the refined Lagrange bound of
    sin/cos) arguments; at random points z and remainder values at +-rad the exact value of every output
    lies within polynomial + remainder, and every remainder is >= the reference's."""
    x, y, u = symbol("x"), symbol("y"), symbol("u")
    exprs = [parse_arith(t, ["x", "y", "u"]) for t in PROGRAMS[which]]
    prog = compile_program(exprs, [x, y, u], linear_head=True)
    Bs = basis(n, k)
    rng = np.random.default_rng(100 * which + 10 * n + k)
    S = 4
    coef = rng.normal(size=(S, 3, Bs.N)) * width / (1 + Bs.deg) ** 2
    coef[:, :, 0] = rng.uniform(-1.2, 1.2, size=(S, 3))
    rad = np.abs(rng.normal(size=(S, 3))) * width * 1e-3
    (jc, jr, jbad, jlo, jhi), (nc, nr_, nbad) = _run_both(prog, Bs, coef, rad, cutoff=0.0)
    assert not jbad.any() and not nbad.any()
    # the same coefficients up to summation order; each remainder at least the reference's
    assert np.allclose(jc, nc, rtol=1e-12, atol=1e-15)
    assert np.all(jr >= nr_)
    zs = rng.uniform(-1, 1, size=(8, n))
    zs[0], zs[1] = 1.0, -1.0
    for z in zs:
        for s in range(S):
            d = rad[s] * rng.choice([-1.0, 1.0], 3)
            env = {v: _poly_arb(Bs, coef[s, i], z) + arb(float(d[i])) for i, v in enumerate((x, y, u))}
            for i, e in enumerate(exprs):
                exact = arb_eval(e, env)
                assert _within(Bs, jc[s, i], jr[s, i], z, exact), (PROGRAMS[which][i], s, z)
                pz = _poly_arb(Bs, jc[s, i], z)  # the polynomial's range
                assert not (pz < arb(float(jlo[s, i])) or pz > arb(float(jhi[s, i])))


@pytest.mark.parametrize("rescale", [False, True])
def test_run_program_cutoff_keeps_enclosure(rescale):
    """A coarse cutoff moves coefficients into the remainder; the exact values stay enclosed."""
    x, y, u = symbol("x"), symbol("y"), symbol("u")
    exprs = [parse_arith(t, ["x", "y", "u"]) for t in PROGRAMS[0]]
    prog = compile_program(exprs, [x, y, u], linear_head=True)
    Bs = basis(2, 4)
    rng = np.random.default_rng(5)
    S = 3
    coef = rng.normal(size=(S, 3, Bs.N)) * 0.1 / (1 + Bs.deg) ** 2
    rad = np.full((S, 3), 1e-6)
    (jc, jr, *_), (nc, nr_, _) = _run_both(prog, Bs, coef, rad, cutoff=1e-3, rescale=rescale)
    assert np.count_nonzero(jc) < np.count_nonzero(nc)  # something was swept
    for z in rng.uniform(-1, 1, size=(10, 2)):
        for s in range(S):
            env = {v: _poly_arb(Bs, coef[s, i], z) for i, v in enumerate((x, y, u))}
            for i, e in enumerate(exprs):
                assert _within(Bs, jc[s, i], jr[s, i], z, arb_eval(e, env))


def test_run_program_flags_vanishing_denominator():
    x, y, u = symbol("x"), symbol("y"), symbol("u")
    prog = compile_program([parse_arith("x + 1/y", ["x", "y", "u"]), y], [x, y, u], linear_head=True)
    Bs = basis(2, 3)
    coef = np.zeros((2, 3, Bs.N))
    coef[:, 1, 0] = [0.05, 2.0]
    coef[:, 1, Bs.linear_index[0]] = 0.1
    _, _, bad, _, _ = jit.run_program(*jit.encode_program(prog), np.ascontiguousarray(coef[:, :2]), np.zeros((2, 2)),
                                      np.ascontiguousarray(coef[:, 2:]), np.zeros((2, 1)), *Bs.tables(),
                                      1e-10, False)
    assert bad.tolist() == [True, False]


# ------------------------------------------------------------------------------------------- intervals
INTERVAL_EXPRS = ["sin(x)", "cos(x)", "exp(x)", "1/x", "x**2", "x**3", "x**4*y", "3*x*y - 2/5", "cos(x)**2/(3 - y)",
                  "x + y + 7/3"]


def _iv_program():
    x, y = symbol("x"), symbol("y")
    exprs = [parse_arith(t, ["x", "y"]) for t in INTERVAL_EXPRS]
    return exprs, compile_program(exprs, [x, y]), (x, y)


def _run_iv(prog, lo, hi):
    k = len(prog.outputs)
    J_lo = np.zeros((lo.shape[0], 1, k))
    J_hi = np.zeros((lo.shape[0], 1, k))
    bad = jit.run_interval_program(*jit.encode_program(prog), lo, hi, np.zeros(k, dtype=np.int64),
                                   np.arange(k, dtype=np.int64), J_lo, J_hi)
    return J_lo[:, 0], J_hi[:, 0], bad


_near = st.tuples(st.integers(-9, 9), st.sampled_from([0.0, 1e-15, -1e-15, 1e-9, -1e-9, 1e-3, -0.3, 0.7]))


@settings(max_examples=60, deadline=None)
@given(a=_near, w=st.sampled_from([0.0, 1e-12, 1e-6, 0.01, 0.5, 2.0, 7.0]),
       ylo=st.sampled_from([-1e-300, 0.0, 0.5, -4.0, 1e3]), yw=st.sampled_from([0.0, 1e-9, 0.3, 5.0]))
def test_interval_program_encloses_arb(a, w, ylo, yw):
    """Boxes at and around k pi/2 (extrema of sin and cos), around 0 (the reciprocal), of zero, tiny and
    large widths: the exact value at the endpoints, random points and every k pi/2 inside lies within the
    result; the reciprocal flags exactly the boxes the reference flags."""
    exprs, prog, (x, y) = _iv_program()
    k, off = a
    lo_x = k * math.pi / 2 + off
    lo = np.array([[lo_x, ylo]])
    hi = np.array([[lo_x + w, ylo + yw]])
    J_lo, J_hi, bad = _run_iv(prog, lo, hi)
    ref, rbad = run_interval(prog, [Interval(lo[:, 0], hi[:, 0]), Interval(lo[:, 1], hi[:, 1])])
    assert bad.tolist() == rbad.tolist()
    X = [arb(lo_x), arb(lo_x + w)] + [arb(lo_x) + (arb(lo_x + w) - arb(lo_x)) * arb(f) for f in (0.25, 0.5, 0.9)]
    half_pi = arb.pi() / 2
    for j in range(int(math.floor(lo_x / (math.pi / 2))) - 1, int(math.ceil((lo_x + w) / (math.pi / 2))) + 2):
        p = half_pi * j
        if not (p < arb(lo_x)) and not (p > arb(lo_x + w)):
            X.append(p)
    Y = [arb(ylo), arb(ylo + yw), arb(ylo) + arb(yw) / 2]
    for xv in X:
        for yv in Y:
            for i, e in enumerate(exprs):
                if INTERVAL_EXPRS[i] in ("1/x",) and bad[0]:
                    continue
                if "3 - y" in INTERVAL_EXPRS[i] and ylo + yw >= 3 >= ylo:
                    continue
                try:
                    v = arb_eval(e, {x: xv, y: yv})
                except ZeroDivisionError:
                    continue
                if not v.is_finite():
                    continue
                assert not (v < arb(float(J_lo[0, i])) or v > arb(float(J_hi[0, i]))), (INTERVAL_EXPRS[i], lo, hi)


def test_interval_program_unbounded_inputs():
    """Infinite endpoints give unbounded or [-1, 1] results, containing the reference interval layer's."""
    exprs, prog, _ = _iv_program()
    lo = np.array([[-np.inf, 0.0], [1.0, -np.inf]])
    hi = np.array([[np.inf, 1.0], [2.0, np.inf]])
    J_lo, J_hi, bad = _run_iv(prog, lo, hi)
    ref, rbad = run_interval(prog, [Interval(lo[:, 0], hi[:, 0]), Interval(lo[:, 1], hi[:, 1])])
    assert bad.tolist() == rbad.tolist() == [True, True]  # 1/x with 0 in x; 3 - y with y unbounded
    for i, text in enumerate(INTERVAL_EXPRS):
        unbounded = ~np.isfinite(ref[i].lo) | ~np.isfinite(ref[i].hi)
        assert np.all(J_lo[unbounded, i] == ref[i].lo[unbounded]) and np.all(J_hi[unbounded, i] == ref[i].hi[unbounded])
        if text in ("sin(x)", "cos(x)"):
            assert np.all(J_lo[:, i] >= -1.0) and np.all(J_hi[:, i] <= 1.0) and np.all(J_lo[0, i] == -1.0)


# ------------------------------------------------------------------------------------------- the engine
def _batch(case, B, seed):
    ctrl = case.controller
    rng = np.random.default_rng(seed)
    Ks = np.stack([ctrl.K] + [ctrl.K * (1 + 0.02 * rng.standard_normal(ctrl.K.shape)) for _ in range(B - 1)])
    return Ks, np.stack([ctrl.b] * B)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_batch_element_is_independent_of_its_batch(name):
    """Each element run alone and inside two differently composed batches (eps > 0, perturbed controllers,
    state clips, spec): the same status, failed step, boxes and atom bounds, bit for bit."""
    case = benchmark_case(name, eps=1e-3)
    H = min(case.horizon, 40)
    Ks, bs = _batch(case, 4, 3)
    Ks[3] = Ks[3] * 1.5  # one aggressive controller (its sets move and re-evaluate differently)
    ctrl = case.controller
    opts = dict(spec=case.spec, state_clip=case.state_clip)
    full = reach_batch(case.model, Ks, bs, ctrl.low, ctrl.high, case.init_box, H, **opts)
    rev = reach_batch(case.model, Ks[::-1], bs[::-1], ctrl.low, ctrl.high, case.init_box, H, **opts)
    for i in range(4):
        one = reach_batch(case.model, Ks[i:i + 1], bs[i:i + 1], ctrl.low, ctrl.high, case.init_box, H, **opts)
        for res, j in ((full, i), (rev, 3 - i)):
            assert res.status[j] == one.status[0] and res.failed_step[j] == one.failed_step[0], (name, i)
            assert np.array_equal(res.boxes[j], one.boxes[0], equal_nan=True), (name, i)
            if one.atom_upper is not None:
                assert np.array_equal(res.atom_upper[j], one.atom_upper[0], equal_nan=True), (name, i)


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "lalo"])
def test_monte_carlo_containment(name):
    """Random and bang-bang +-eps noise on the true dynamics, 2000 initial points with the box vertices:
    inside every box at every step."""
    case = benchmark_case(name, eps=1e-3)
    H = min(case.horizon, 60)
    ctrl = case.controller
    res = reach_batch(case.model, ctrl.K[None], ctrl.b[None], ctrl.low, ctrl.high, case.init_box, H,
                      spec=case.spec, order=4, state_clip=case.state_clip)
    boxes = res.boxes[0]
    rng = np.random.default_rng(9)
    x0 = sample_initial(case.init_box, 2000, rng)
    for noise in ("random", "bang"):
        traj = simulate(case.model, ctrl, x0, H, noise=noise, state_clip=case.state_clip, rng=rng)
        lo, hi = boxes[: H + 1, None, :, 0], boxes[: H + 1, None, :, 1]
        assert np.all((traj >= lo) & (traj <= hi)), (name, noise)


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_jacobian_kernel_encloses_arb(name):
    """The interval Jacobian (sin, cos, a division) on random boxes over states and actions: at the corners
    and random points of each box the exact derivative (arb) lies in the kernel's entry."""
    import sympy

    case = benchmark_case(name)
    cm = compile_model(case.model)
    syms = list(case.model.symbols)
    rng = np.random.default_rng(2)
    B = 6
    c = rng.uniform(-1, 1, size=(B, cm.n + cm.m))
    r = rng.uniform(0, 0.5, size=(B, cm.n + cm.m))
    lo, hi = c - r, c + r
    J_lo = np.zeros((B, cm.n, cm.n + cm.m))
    J_hi = np.zeros((B, cm.n, cm.n + cm.m))
    bad = jit.run_interval_program(*jit.encode_program(cm.jac), lo, hi, cm.jac_rows, cm.jac_cols, J_lo, J_hi)
    derivs = {(i, j): sympy.diff(e, s) for i, e in enumerate(case.model.exprs) for j, s in enumerate(syms)}
    for b in range(B):
        if bad[b]:
            continue
        for f in [np.zeros(len(syms)), np.ones(len(syms))] + [rng.uniform(0, 1, len(syms)) for _ in range(3)]:
            env = {s: arb(float(lo[b, q])) + (arb(float(hi[b, q])) - arb(float(lo[b, q]))) * arb(float(f[q]))
                   for q, s in enumerate(syms)}
            for i, j in cm.jac_entries:
                v = arb_eval(derivs[(i, j)], env)
                assert not (v < arb(float(J_lo[b, i, j])) or v > arb(float(J_hi[b, i, j]))), (name, b, i, j)
