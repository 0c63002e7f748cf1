"""The exact Jacobian of a model in modal coordinates (the chain rule through z = T s, handed to the engine
as a ``velm.reach.ExactJacobian``) is the derivative of its expressions: equal to sympy's differentiation at
random points in 200-bit arb arithmetic; the engine refuses it for other expressions."""

from __future__ import annotations

import numpy as np
import pytest
import sympy

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from arb_oracle import arb_eval  # noqa: E402

from velm.control.coords import closed_loop_matrix, modal_coordinates  # noqa: E402
from velm.bench.cases import benchmark_case  # noqa: E402
from velm.errors import ReachError  # noqa: E402
from velm.reach import ExactJacobian, compile_model, jit  # noqa: E402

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
    jac = co.jacobian(zm)
    assert isinstance(jac, ExactJacobian) and jac.matches(zm)
    J = jac.rows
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
    cm = compile_model(zm, jac)
    assert cm.jac is None or len(cm.jac_entries) == sum(1 for row in J for d in row if d.free_symbols)


def test_exact_jacobian_is_refused_for_other_expressions():
    """The Jacobian belongs to the very expressions it was built for: passed with a model whose expressions
    are others (equal or not) it is a ReachError, and the model without it is differentiated by sympy, giving
    the same interval Jacobian as the exact one on the model it belongs to."""
    import dataclasses

    case = benchmark_case("pendulum")
    ctrl = case.controller
    A = closed_loop_matrix(case.model, ctrl.K, ctrl.b, case.init_box.mean(axis=1), ctrl.low, ctrl.high)
    co = modal_coordinates(A)
    zm = co.model(case.model)
    jac = co.jacobian(zm)
    other = dataclasses.replace(zm, exprs=[e * 2 for e in zm.exprs])
    assert co.jacobian(other) is None
    with pytest.raises(ReachError, match="jacobian"):
        compile_model(other, jac)
    with pytest.raises(ReachError, match="jacobian"):
        compile_model(zm, jac.rows)  # not an ExactJacobian
    k = len(zm.symbols)
    lo = np.array([[0.1 * (q + 1) for q in range(k)]])
    hi = lo + 0.05

    def interval_jacobian(cm):
        Jlo = np.zeros((1, cm.n, cm.n + cm.m))
        Jhi = np.zeros((1, cm.n, cm.n + cm.m))
        jit.run_interval_program(*jit.encode_program(cm.jac), lo, hi, cm.jac_rows, cm.jac_cols, Jlo, Jhi)
        return Jlo + cm.const_jac_lo, Jhi + cm.const_jac_hi

    exact, diffed = interval_jacobian(compile_model(zm, jac)), interval_jacobian(compile_model(zm))
    # the same real functions: the two enclosures of every entry overlap
    assert np.all(np.maximum(exact[0], diffed[0]) <= np.minimum(exact[1], diffed[1]))
