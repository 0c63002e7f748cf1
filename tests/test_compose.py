"""The model in modal coordinates, composed at the program level (``velm.reach.compose``), against an exact
oracle: the transformed expressions z' = T f(T^-1 z, a) built in sympy with exact rationals and evaluated in
200-bit arb arithmetic. Its interval Jacobian contains the oracle's derivatives at random points of random
boxes; one reachability step from a z-box contains the oracle's images (Monte Carlo, with the error eps_z) and
is as tight as the step of the sympy-transformed model; a composition with a wrong inverse is caught."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
import sympy

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from arb_oracle import arb_eval  # noqa: E402

from velm.bench.cases import benchmark_case  # noqa: E402
from velm.control.coords import closed_loop_matrix, modal_coordinates  # noqa: E402
from velm.errors import ReachError  # noqa: E402
from velm.expr import symbol  # noqa: E402
from velm.model import SymbolicModel  # noqa: E402
from velm.reach import PrecompiledModel, compile_model, jit, reach_batch  # noqa: E402
from velm.reach.compose import change_coordinates  # noqa: E402

ctx.prec = 200
NAMES = ["pendulum", "cartpole", "lalo", "acc", "obstacle", "road_2d"]


def _case(name):
    case = benchmark_case(name)
    ctrl = case.controller
    A = closed_loop_matrix(case.model, ctrl.K, ctrl.b, case.init_box.mean(axis=1), ctrl.low, ctrl.high)
    co = modal_coordinates(A, merge_gap=0.05)
    assert not co.identity, name
    return case, co


def _oracle(co, model) -> tuple[list, list]:
    """The z-model's expressions (exact rationals) and symbols (z, a), built by substitution in sympy."""
    n = co.n
    z = [symbol(f"zz{i}") for i in range(n)]
    s_of_z = {symbol(nm): sum(co.Tinv_exact[i, j] * z[j] for j in range(n)) for i, nm in enumerate(model.state_names)}
    fz = [e.xreplace(s_of_z) for e in model.exprs]
    T = [[sympy.Rational(Fraction(float(co.T[i, j]))) for j in range(n)] for i in range(n)]
    exprs = [sympy.Add(*[T[k][l] * fz[l] for l in range(n)]) for k in range(n)]
    return exprs, z + [symbol(nm) for nm in model.action_names]


def _jacobian_box(cm, lo, hi):
    Jlo = np.broadcast_to(cm.const_jac_lo, (1,) + cm.const_jac_lo.shape).copy()
    Jhi = np.broadcast_to(cm.const_jac_hi, (1,) + cm.const_jac_hi.shape).copy()
    if cm.jac is not None:
        jit.run_interval_program(*jit.encode_program(cm.jac), lo[None], hi[None], cm.jac_rows, cm.jac_cols, Jlo, Jhi)
    return Jlo[0], Jhi[0]


def _jacobian_contains(cm, exprs, syms, rng, centre, boxes=3, points=3) -> bool:
    """Whether the interval Jacobian over random boxes around ``centre`` contains the oracle's derivatives at
    random points of them."""
    k = len(syms)
    D = [[sympy.diff(e, s) for s in syms] for e in exprs]
    for _ in range(boxes):
        mid = centre + rng.uniform(-0.2, 0.2, k)
        half = rng.uniform(0.01, 0.1, k)
        Jlo, Jhi = _jacobian_box(cm, mid - half, mid + half)
        for _ in range(points):
            x = mid + rng.uniform(-1, 1, k) * half
            env = {s: arb(float(v)) for s, v in zip(syms, x)}
            for i, row in enumerate(D):
                for j, d in enumerate(row):
                    v = arb_eval(d, env) if d != 0 else arb(0)
                    if not (Jlo[i, j] <= float(v.mid()) - float(v.rad())
                            and float(v.mid()) + float(v.rad()) <= Jhi[i, j]):
                        return False
    return True


@pytest.mark.parametrize("name", NAMES)
def test_composed_jacobian_contains_the_exact_derivatives(name):
    case, co = _case(name)
    zm = co.model(case.model)
    assert isinstance(zm, PrecompiledModel)
    exprs, syms = _oracle(co, case.model)
    centre = np.concatenate([co.z_of(case.init_box.mean(axis=1)[None])[0], np.zeros(zm.n_action)])
    assert _jacobian_contains(zm.compiled, exprs, syms, np.random.default_rng(3), centre)


@pytest.mark.parametrize("name", NAMES)
def test_one_step_contains_the_exact_images_and_is_as_tight_as_sympy(name):
    case, co = _case(name)
    ctrl = case.controller
    zm = co.model(case.model)
    exprs, syms = _oracle(co, case.model)
    zbox = co.to_z(case.init_box)
    Kz = co.gains(np.asarray(ctrl.K))[None, :1]
    b = np.asarray(ctrl.b)[None, :1]
    res = reach_batch(zm, Kz, b, ctrl.low, ctrl.high, zbox, 1, order=4)
    assert res.status[0] == "ok"
    box = res.boxes[0, 1]
    rng = np.random.default_rng(5)
    n = co.n
    for _ in range(40):
        z = rng.uniform(zbox[:, 0], zbox[:, 1])
        a = np.clip(Kz[0, 0] @ z + b[0, 0], ctrl.low, ctrl.high)
        env = {s: arb(float(v)) for s, v in zip(syms, np.concatenate([z, a]))}
        for k in range(n):
            v = arb_eval(exprs[k], env)
            assert box[k, 0] <= float(v.mid()) - float(v.rad()) and float(v.mid()) + float(v.rad()) <= box[k, 1]
    # the sympy-transformed model, compiled from its expressions, gives the same enclosure up to rounding
    # (or a looser one: the composed sine of a linear TM is never worse)
    oracle_model = SymbolicModel([s.name for s in syms[:n]], case.model.action_names, exprs, zm.eps)
    ref = reach_batch(oracle_model, Kz, b, ctrl.low, ctrl.high, zbox, 1, order=4).boxes[0, 1]
    assert np.all(box[:, 1] - box[:, 0] <= (ref[:, 1] - ref[:, 0]) * (1 + 1e-9) + 1e-300)


def test_a_wrong_inverse_is_caught():
    """Mutation: composing with a perturbed T^-1 gives a Jacobian the oracle check rejects."""
    case, co = _case("lalo")
    exprs, syms = _oracle(co, case.model)
    n = co.n
    wrong = [[co.Tinv_exact[i, j] * (sympy.Rational(11, 10) if i == j else 1) for j in range(n)] for i in range(n)]
    cm = change_coordinates(compile_model(case.model), case.model.symbols, co.T, wrong)
    centre = np.concatenate([co.z_of(case.init_box.mean(axis=1)[None])[0], np.zeros(case.model.n_action)])
    assert not _jacobian_contains(cm, exprs, syms, np.random.default_rng(3), centre)


def test_precompiled_model_must_match_its_names():
    case, co = _case("pendulum")
    zm = co.model(case.model)
    bad = PrecompiledModel(zm.state_names[:1], zm.action_names, zm.eps[:1], zm.compiled)
    with pytest.raises(ReachError, match="precompiled"):
        compile_model(bad)


def test_composing_twice_or_a_wrong_shape_is_refused():
    case, co = _case("lalo")
    zm = co.model(case.model)
    with pytest.raises(ReachError, match="already composed"):
        change_coordinates(zm.compiled, zm.symbols, co.T, [[co.Tinv_exact[i, j] for j in range(co.n)]
                                                            for i in range(co.n)])
    with pytest.raises(ReachError, match="must be"):
        change_coordinates(compile_model(case.model), case.model.symbols, co.T[:2, :2], [[1, 0], [0, 1]])
