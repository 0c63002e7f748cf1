"""The operon backend: the adapter (string export without eval, simplification) and accuracy (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest
import sympy

from velm.benchmarks import card, collect, make
from velm.errors import ModelError
from velm.expr import symbol
from velm.model import LearnConfig, OperonConfig, learn, nrmse
from velm.model.operon import fit_operon_dim, operon_to_sympy, simplify_increment

TEST = LearnConfig(operon=OperonConfig.test_preset())


def test_operon_string_is_parsed_not_evaluated():
    text = "((-0.00000000044727078) + (1.00000000000000000 * (sin((1.00000011920928955 * _v0)) - ((-1.2232) * _v2))))"
    e = operon_to_sympy(text, ["theta", "omega", "u"])
    th, u = symbol("theta"), symbol("u")
    assert e.free_symbols == {th, u}
    assert all(isinstance(c, sympy.Rational) for c in e.atoms(sympy.Number))  # exact decimals
    with pytest.raises(ModelError, match="cannot read"):
        operon_to_sympy("(nan * _v0)", ["theta"])
    with pytest.raises(ModelError, match="cannot read"):
        operon_to_sympy("__import__('os')", ["theta"])


def test_simplify_keeps_accuracy_and_shrinks_constants():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (300, 2))
    y = 0.5 * np.sin(2 * X[:, 0]) + 0.1 * X[:, 1]
    x0, x1 = symbol("a"), symbol("b")
    raw = sympy.Rational(-44727078, 10**17) + sympy.Integer(1) * (
        sympy.Rational(4999999, 10**7) * sympy.sin(sympy.Rational(200000012, 10**8) * x0) + sympy.Rational(1, 10) * x1
    )
    s = simplify_increment(raw, [x0, x1], X, y, digits=7)
    fn = sympy.lambdify([x0, x1], s)
    assert np.sqrt(np.mean((fn(X[:, 0], X[:, 1]) - y) ** 2)) < 1e-6
    assert sympy.sin(2 * x0) in s.atoms(sympy.sin)  # 2.00000012 rounded to 2 at float32 precision
    assert len(sympy.Add.make_args(s)) == 2  # the 4e-10 offset is gone


def test_fit_operon_dim_small():
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (200, 2))
    y = 0.02 * (2.4525 * np.sin(X[:, 0]) + 3.0 * X[:, 1])
    cfg = OperonConfig(population_size=200, generations=20, max_length=20, time_limit=3.0)
    e, stats = fit_operon_dim(X, y, ["theta", "u"], cfg, seed=0, time_limit=3.0)
    fn = sympy.lambdify([symbol("theta"), symbol("u")], e)
    assert np.sqrt(np.mean((fn(X[:, 0], X[:, 1]) - y) ** 2)) / y.std() < 1e-2
    assert stats["generations"] >= 1


def _check(name, cfg=TEST):
    c = card(name)
    m = learn(collect(make(name), 4, seed=0), c, backend="operon", seed=0, config=cfg)
    assert np.all(np.array(m.meta["nrmse_holdout"]) <= 1e-2), m.meta["nrmse_holdout"]
    fresh = collect(make(name), 4, seed=1000)
    assert np.all(nrmse(m.predict(fresh.states, fresh.actions), fresh.next_states) <= 1e-2)
    assert all(d["backend"] == "operon" for d in m.meta["dims"])
    assert np.all(m.eps >= np.array(m.meta["max_residual"])) and 0 < m.delta < 1
    return m


def test_operon_pendulum():
    m = _check("pendulum")
    sins = m.exprs[1].atoms(sympy.sin)
    assert any(symbol("theta") in s.free_symbols for s in sins)  # the true sin(theta) term


def test_operon_obstacle():
    _check("obstacle")


@pytest.mark.slow
def test_operon_lalo():
    _check("lalo")


@pytest.mark.slow
def test_operon_cartpole_medium_preset():
    """The test preset gets cartpole's x_dot to about 1e-2 on fresh episodes (borderline); the medium one
    meets 1e-2 with a margin."""
    _check("cartpole", LearnConfig(operon=OperonConfig.medium_preset()))
