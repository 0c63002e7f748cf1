"""velm.model.learn with the sparse backend: accuracy, true terms, determinism, bad data (issue 4)."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import sympy

from velm.benchmarks import card, collect, make
from velm.errors import ConfigError, ModelError
from velm.expr import symbol
from velm.model import LearnConfig, OperonConfig, SparseConfig, learn, nrmse
from velm.model.sparse import SparseFit

learn_mod = importlib.import_module("velm.model.learn")

ACCURACY = ["pendulum", "cartpole", "obstacle", "lalo"]


def _data(name, episodes=4, seed=0):
    return collect(make(name), episodes, seed=seed)


@pytest.fixture(scope="module")
def sparse_models():
    return {name: learn(_data(name), card(name), backend="sparse", seed=0) for name in ACCURACY}


@pytest.mark.parametrize("name", ACCURACY)
def test_sparse_nrmse_held_out_and_fresh(sparse_models, name):
    m = sparse_models[name]
    # on the held-out part of the 4 random episodes (what learn reports) ...
    assert np.all(np.array(m.meta["nrmse_holdout"]) <= 1e-3)
    # ... and recomputed on 4 fresh random episodes, normalised by the next-state std
    fresh = _data(name, 4, seed=1000)
    err = nrmse(m.predict(fresh.states, fresh.actions), fresh.next_states)
    assert err.shape == (m.n_state,)
    assert np.all(err <= 1e-3), err


@pytest.mark.parametrize("name", ACCURACY)
def test_sparse_matches_true_dynamics(sparse_models, name):
    m = sparse_models[name]
    truth = card(name).true_model()
    fresh = _data(name, 2, seed=7)
    diff = np.abs(m.predict(fresh.states, fresh.actions) - truth.predict(fresh.states, fresh.actions))
    scale = 1.0 + np.abs(fresh.next_states).max(axis=0)
    assert np.all(diff.max(axis=0) <= 1e-8 * scale)


def _coeff(expr, term):
    return float(sympy.expand(expr).coeff(term))


def test_pendulum_expression_has_the_true_terms(sparse_models):
    m = sparse_models["pendulum"]
    th, om, u = symbol("theta"), symbol("omega"), symbol("u")
    e_theta, e_omega = m.exprs
    assert sympy.sin(th) in e_omega.atoms(sympy.sin)
    assert _coeff(e_omega, sympy.sin(th)) == pytest.approx(0.02 * 2.4525, rel=1e-9)
    assert _coeff(e_omega, u) == pytest.approx(0.06, rel=1e-9)
    assert _coeff(e_omega, om) == pytest.approx(1.0, rel=1e-9)
    assert _coeff(e_theta, om) == pytest.approx(0.02, rel=1e-9)
    assert len(sympy.Add.make_args(sympy.expand(e_omega))) == 3  # sparse: nothing spurious
    assert "sin(theta)" in m.pretty()


def test_other_expressions_have_the_true_terms(sparse_models):
    th = symbol("theta")
    cp = sparse_models["cartpole"].exprs
    assert sympy.sin(th) in cp[3].atoms(sympy.sin) and sympy.cos(th) in cp[3].atoms(sympy.cos)
    x2, x3 = symbol("x2"), symbol("x3")
    assert _coeff(sparse_models["lalo"].exprs[2], x2 * x3) == pytest.approx(-0.08, rel=1e-9)
    ax = symbol("ax")
    assert _coeff(sparse_models["obstacle"].exprs[2], ax) == pytest.approx(0.04, rel=1e-9)


def test_model_records_bound_and_meta(sparse_models):
    m = sparse_models["pendulum"]
    meta = m.meta
    assert meta["backend"] == "sparse" and meta["target"] == "increment"
    assert meta["n_fit"] + meta["n_holdout"] == 400
    n_hold = meta["n_holdout"]
    assert m.confidence == pytest.approx(0.95)
    assert m.delta == pytest.approx(min(1.0, 2 * np.log(2 / 0.05) / n_hold))
    assert np.all(m.eps >= np.array(meta["max_residual"]))
    assert np.all(m.eps > 0)


def test_sparse_is_deterministic():
    d = _data("cartpole")
    a = learn(d, card("cartpole"), seed=3)
    b = learn(d, card("cartpole"), seed=3)
    assert [str(e) for e in a.exprs] == [str(e) for e in b.exprs]
    assert np.array_equal(a.eps, b.eps)


def test_acc_fresh_transitions_outside_F_at_most_delta():
    """Gaussian noise: eps is finite, so some fresh transitions leave F, but at most delta_M of them."""
    c = card("acc")
    m = learn(_data("acc", 4, seed=0), c, seed=0)
    assert m.eps[1] > 1e-3  # the noise dt*w is resolved into eps, not fitted away
    fresh = _data("acc", 20, seed=500)  # 6000 fresh transitions
    inside = m.contains(fresh.states, fresh.actions, fresh.next_states)
    frac = float(np.mean(~inside.all(axis=1)))
    M = len(fresh)
    slack = 3.0 * np.sqrt(m.delta * (1 - m.delta) / M)
    assert frac <= m.delta + slack, (frac, m.delta)
    # the bound is not vacuous here: delta_M is small
    assert m.delta < 0.02


# ------------------------------------------------------------------ bad data
def test_nonfinite_rows_are_dropped_and_counted():
    d = _data("pendulum")
    S, A, S2 = d.states.copy(), d.actions.copy(), d.next_states.copy()
    S[3, 0] = np.nan
    A[10, 0] = np.inf
    S2[20, 1] = -np.inf
    S2[21, 0] = np.nan
    m = learn((S, A, S2), card("pendulum"))
    assert m.meta["n_dropped_nonfinite"] == 4
    assert m.meta["n_fit"] + m.meta["n_holdout"] == len(d) - 4
    assert np.all(np.isfinite(m.eps))
    assert np.all(np.array(m.meta["nrmse_holdout"]) <= 1e-3)


def test_too_many_nonfinite_rows_are_refused():
    d = _data("pendulum")
    S = d.states.copy()
    S[::5, 0] = np.nan  # 20 %
    with pytest.raises(ModelError, match="max_bad_fraction"):
        learn((S, d.actions, d.next_states), card("pendulum"))
    m = learn((S, d.actions, d.next_states), card("pendulum"), config=LearnConfig(max_bad_fraction=0.3))
    assert m.meta["n_dropped_nonfinite"] == 80


def test_too_few_samples_is_a_clear_error():
    d = _data("pendulum")
    with pytest.raises(ModelError, match="too few usable transitions"):
        learn((d.states[:15], d.actions[:15], d.next_states[:15]), card("pendulum"))


def test_wrong_shapes_and_backend_are_clear_errors():
    d = _data("pendulum")
    with pytest.raises(ModelError, match="state columns"):
        learn((d.states[:, :1], d.actions, d.next_states[:, :1]), card("pendulum"))
    with pytest.raises(ModelError, match="unknown model backend"):
        learn(d, card("pendulum"), backend="neural")
    with pytest.raises(ModelError, match="states, actions and next_states"):
        learn(42, card("pendulum"))


def test_successors_on_the_clip_bound_are_left_out():
    """obstacle clips the state to [-5, 5]: a clipped successor is not f(s, a) and must not be fitted."""
    c = card("obstacle")
    env = make("obstacle")
    d = _data("obstacle")
    rows = [[], [], []]
    rng = np.random.default_rng(0)
    for k in range(60):  # start next to the wall x = 5 moving towards it: the successor gets clipped
        s, _ = env.reset(seed=k, options={"state": [4.99, rng.uniform(-1, 1), rng.uniform(1, 3), 0.0]})
        a = rng.uniform(-1, 1, 2)
        s2, *_ = env.step(a)
        assert s2[0] == 5.0
        rows[0].append(s), rows[1].append(a), rows[2].append(s2)
    S = np.vstack([d.states, rows[0]])
    A = np.vstack([d.actions, rows[1]])
    S2 = np.vstack([d.next_states, rows[2]])
    m = learn((S, A, S2), c)
    assert m.meta["n_dropped_clipped"] >= 60
    assert _coeff(m.exprs[0], symbol("vx")) == pytest.approx(0.04, rel=1e-9)
    # without the card's clip information the clipped rows poison the fit of x'
    class NoClip:
        state_names, action_names = c.state_names, c.action_names
        state_clip_low = state_clip_high = None

    bad = learn((S, A, S2), NoClip())
    assert bad.meta["n_dropped_clipped"] == 0
    assert m.meta["dims"][0]["terms"] == 1  # x' = x + 0.04*vx
    assert bad.meta["dims"][0]["terms"] > 1  # contorted to pass through the clipped rows


def test_nonfinite_fit_is_refitted_never_handed_on(monkeypatch):
    calls = []
    real = learn_mod.fit_sparse

    def flaky(X, Y, names, n_state, cfg, rng, dims=None):
        calls.append(list(dims))
        fits = real(X, Y, names, n_state, cfg, rng, dims=dims)
        if len(calls) == 1:  # the first fit of omega is NaN on the data: sqrt of a negative number
            fits[1] = SparseFit(sympy.sqrt(symbol("theta") - 100), "poly", "test", 1, 0.0)
        return fits

    monkeypatch.setattr(learn_mod, "fit_sparse", flaky)
    m = learn(_data("pendulum"), card("pendulum"))
    assert calls == [[0, 1], [1]]  # only the bad dimension is refitted
    assert m.meta["dims"][1]["refits"] == 1 and m.meta["dims"][0]["refits"] == 0
    assert not m.exprs[1].has(sympy.sqrt(symbol("theta") - 100))
    assert np.all(np.isfinite(m.predict(np.zeros((1, 2)), np.zeros((1, 1)))))


def test_always_nonfinite_fit_falls_back_or_errors(monkeypatch):
    real = learn_mod.fit_sparse

    def broken(X, Y, names, n_state, cfg, rng, dims=None):
        fits = real(X, Y, names, n_state, cfg, rng, dims=dims)
        if 1 in fits:
            fits[1] = SparseFit(1 / (symbol("u") - symbol("u")), "poly", "test", 1, 0.0)  # zoo
        return fits

    monkeypatch.setattr(learn_mod, "fit_sparse", broken)
    with pytest.raises(ModelError, match="could not fit a finite expression"):
        learn(_data("pendulum"), card("pendulum"), config=LearnConfig(fallback=False))
    tiny = OperonConfig(population_size=50, generations=5, max_length=10, time_limit=2.0)
    m = learn(_data("pendulum"), card("pendulum"), config=LearnConfig(operon=tiny))
    assert m.meta["dims"][1]["backend"] == "operon"  # the other backend stepped in
    assert m.meta["dims"][1]["refits"] == 3
    assert np.all(np.isfinite(m.eps))


def test_config_validation_and_from_dict():
    with pytest.raises(ConfigError):
        SparseConfig(trig="tan")
    with pytest.raises(ConfigError):
        LearnConfig(inflation=0.9)
    with pytest.raises(ConfigError, match="paper's grammar"):
        OperonConfig(symbols="add,exp,variable")
    with pytest.raises(ConfigError, match="unknown"):
        LearnConfig.from_dict({"fit_fraction": 0.5, "nope": 1})
    cfg = LearnConfig.from_dict({"beta": 0.01, "sparse": {"degree": 3, "thresholds": [0.0, 1e-3]}})
    assert cfg.beta == 0.01 and cfg.sparse.degree == 3 and cfg.sparse.thresholds == (0.0, 1e-3)
    assert LearnConfig.from_dict(cfg.to_dict()) == cfg


def test_beta_and_fit_fraction_change_the_bound():
    d = _data("pendulum")
    m1 = learn(d, card("pendulum"), config={"beta": 0.05})
    m2 = learn(d, card("pendulum"), config={"beta": 0.001})
    assert m2.delta > m1.delta and m2.confidence == pytest.approx(0.999)
    m3 = learn(d, card("pendulum"), config={"fit_fraction": 0.25})
    assert m3.meta["n_holdout"] == 300 and m3.delta < m1.delta


def test_operon_nonfinite_fit_is_refitted_with_a_new_seed(monkeypatch):
    import velm.model.operon as op_mod

    real = op_mod.fit_operon_dim
    seeds = []

    def flaky(X, y, names, cfg, seed, time_limit, **kw):
        seeds.append(seed)
        e, stats = real(X, y, names, cfg, seed, time_limit, **kw)
        if len(seeds) == 2:  # the first fit of omega: inf on the data
            return 1 / (symbol("u") - symbol("u") + 0 * symbol("theta")) + e, stats
        return e, stats

    monkeypatch.setattr(op_mod, "fit_operon_dim", flaky)
    tiny = OperonConfig(population_size=50, generations=5, max_length=10, time_limit=2.0)
    m = learn(_data("pendulum"), card("pendulum"), backend="operon", seed=2, config=LearnConfig(operon=tiny))
    assert m.meta["dims"][1]["refits"] == 1 and m.meta["dims"][1]["backend"] == "operon"
    assert len(seeds) == 3 and seeds[2] != seeds[1]  # omega refitted with another seed
    assert np.all(np.isfinite(m.eps))


class _SynthCard:
    state_names = ("p", "q", "r")
    action_names = ("a",)
    state_clip_low = state_clip_high = None


@pytest.mark.parametrize("seed", range(8))
def test_sparse_recovers_random_sparse_dynamics(seed):
    """Random sparse increments built from the grammar are recovered term by term from 400 samples."""
    rng = np.random.default_rng(seed)
    S = rng.uniform(-2, 2, (400, 3))
    A = rng.uniform(-1, 1, (400, 1))
    p, q, r, a = (symbol(n) for n in ("p", "q", "r", "a"))
    pool = [p, q * r, a, sympy.sin(p), sympy.cos(q), q * sympy.sin(r), a * sympy.cos(p), p**2]
    exprs = []
    for s in (p, q, r):
        picks = rng.choice(len(pool), size=2, replace=False)
        coefs = np.round(rng.uniform(0.01, 0.1, 2) * rng.choice([-1, 1], 2), 4)
        exprs.append(s + sum(sympy.Float(c) * pool[k] for c, k in zip(coefs, picks)))
    truth = sympy.lambdify([p, q, r, a], exprs)
    S2 = np.column_stack(truth(S[:, 0], S[:, 1], S[:, 2], A[:, 0]))
    m = learn((S, A, S2), _SynthCard(), seed=seed)
    def terms(e):
        out = {}
        for t in sympy.Add.make_args(sympy.expand(e)):
            c, b = t.as_coeff_Mul()
            out[b] = out.get(b, 0.0) + float(c)
        return out

    for got, want in zip(m.exprs, exprs):
        tg, tw = terms(got), terms(want)
        assert set(tg) == set(tw), (got, want)
        assert all(tg[b] == pytest.approx(tw[b], rel=1e-9) for b in tw)
