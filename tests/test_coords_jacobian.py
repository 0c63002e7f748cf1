"""The Jacobian a model in modal coordinates carries (the chain rule through z = T s) is the exact derivative
of its expressions: equal to sympy's differentiation at random points in 200-bit arb arithmetic."""

from __future__ import annotations

import numpy as np
import pytest
import sympy

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from arb_oracle import arb_eval  # noqa: E402

from velm.control.coords import closed_loop_matrix, modal_coordinates  # noqa: E402
from velm.bench.cases import benchmark_case  # noqa: E402
from velm.reach.engine import compile_model  # noqa: E402

ctx.prec = 200


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "lalo", "acc"])
def test_chain_rule_jacobian_is_exact(name):
    case = benchmark_case(name)
    ctrl = case.controller
    A = closed_loop_matrix(case.model, ctrl.K, ctrl.b, case.init_box.mean(axis=1), ctrl.low, ctrl.high)
    co = modal_coordinates(A)
    if co.identity:  # pragma: no cover - the four cases have well-conditioned modal bases
        pytest.skip("identity coordinates")
    zm = co.model(case.model)
    J = zm._jacobian[2]
    syms = list(zm.symbols)
    assert len(J) == zm.n_state and all(len(row) == len(syms) for row in J)
    rng = np.random.default_rng(4)
    zc = co.z_of(case.init_box.mean(axis=1)[None])[0]
    for _ in range(3):
        point = np.concatenate([zc + rng.uniform(-0.3, 0.3, zm.n_state), rng.uniform(-1, 1, zm.n_action)])
        env = {s: arb(float(v)) for s, v in zip(syms, point)}
        for i, e in enumerate(zm.exprs):
            for j, s in enumerate(syms):
                exact = arb_eval(sympy.diff(e, s), env)
                mine = arb_eval(J[i][j], env)
                d = exact - mine
                assert abs(float(d.mid())) + float(d.rad()) < 1e-40 * (1 + abs(float(exact.mid()))), (name, i, j)
    # the engine takes it: the compiled Jacobian has the same entries as from differentiation
    cm = compile_model(zm)
    assert cm.jac is None or len(cm.jac_entries) == sum(1 for row in J for d in row if d.free_symbols)


def test_carried_jacobian_is_ignored_for_other_expressions():
    """A model whose expressions are not the ones the Jacobian was attached to is differentiated again: its
    interval Jacobian is that of the same expressions without a carried Jacobian."""
    import dataclasses

    from velm.interval import Interval
    from velm.reach.program import run_interval

    case = benchmark_case("pendulum")
    ctrl = case.controller
    A = closed_loop_matrix(case.model, ctrl.K, ctrl.b, case.init_box.mean(axis=1), ctrl.low, ctrl.high)
    zm = modal_coordinates(A).model(case.model)
    other = dataclasses.replace(zm, exprs=[e * 2 for e in zm.exprs])
    other._jacobian = zm._jacobian  # stale on purpose
    fresh = dataclasses.replace(zm, exprs=[e * 2 for e in zm.exprs])
    assert not hasattr(fresh, "_jacobian")
    ins = [Interval(np.array([0.1 * (q + 1)]), np.array([0.1 * (q + 1) + 0.05])) for q in range(len(zm.symbols))]
    got, _ = run_interval(compile_model(other).jac, ins)
    ref, _ = run_interval(compile_model(fresh).jac, ins)
    assert all(np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi) for a, b in zip(got, ref))
    stale, _ = run_interval(compile_model(zm).jac, ins)  # the original: half of the entries
    assert any(not np.array_equal(a.hi, b.hi) for a, b in zip(got, stale))
