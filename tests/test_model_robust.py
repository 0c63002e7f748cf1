"""Model learning on awkward data: float32 transitions, fits with poles, load-independent operon fits."""

from __future__ import annotations

import importlib
import logging
from dataclasses import replace

import numpy as np
import pytest
import sympy

from velm.benchmarks import card, collect, make
from velm.benchmarks.rollout import Transitions
from velm.expr import symbol
from velm.interval import Interval, eval_sympy
from velm.model import LearnConfig, OperonConfig, learn
from velm.model.operon import stop_reason
from velm.model.poles import data_box, denominators, drop_singular_terms, vanishing_denominators
from velm.model.sparse import SparseFit

learn_mod = importlib.import_module("velm.model.learn")
op_mod = importlib.import_module("velm.model.operon")

TINY = OperonConfig(population_size=50, generations=5, max_length=10, time_limit=20.0, n_threads=1)


# ---------------------------------------------------------------------------------------- float32 data
class _F32Card:
    state_names = ("x", "v")
    action_names = ("u",)
    state_clip_low = state_clip_high = None


def _f32_transitions(n: int, seed: int, spread: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x' = x + 0.25 v, v' = v + 0.05 u - 0.125 sin(x), computed in float32 like a float32 simulator
    (like the mountain car: a float32 state of magnitude below 1)."""
    rng = np.random.default_rng(seed)
    S = (spread * rng.uniform([-0.5, -0.1], [0.5, 0.1], (n, 2))).astype(np.float32)
    A = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    x, v, u = S[:, 0], S[:, 1], A[:, 0]
    S2 = np.column_stack([x + np.float32(0.25) * v, v + np.float32(0.05) * u - np.float32(0.125) * np.sin(x)])
    assert S2.dtype == np.float32
    return S, A, S2


def test_float32_values_are_detected_whatever_the_dtype():
    S, A, S2 = _f32_transitions(50, 0)
    assert learn_mod.is_float32_data(S, S2)
    # Transitions.concat (the training loop) stores them in float64 arrays: the values stay float32
    t = Transitions.empty(2, 1).concat(
        Transitions(S, A, S2, np.zeros(50, int), np.arange(50), np.zeros(50), np.zeros(50, bool)))
    assert t.states.dtype == np.float64 and learn_mod.is_float32_data(t.states, t.next_states)
    assert not learn_mod.is_float32_data(S.astype(float) + 1e-12 * np.arange(1, 51)[:, None])
    assert learn_mod.eps_floor_relative(True, LearnConfig()) == np.finfo(np.float32).eps
    assert learn_mod.eps_floor_relative(False, LearnConfig()) == LearnConfig().eps_floor


def test_exact_model_of_float32_data_keeps_fresh_transitions_inside_F():
    S, A, S2 = _f32_transitions(800, 0)
    m = learn((S.astype(float), A.astype(float), S2.astype(float)), _F32Card(), backend="sparse", seed=0)
    assert m.meta["float32_data"] and m.meta["eps_floor_relative"] == pytest.approx(2.0**-23)
    assert all(d["backend"] == "sparse" for d in m.meta["dims"])
    # fresh transitions, also from larger states than the data's (the car pumped up the hill)
    Sf, Af, S2f = _f32_transitions(20000, 1, spread=1.8)
    res = np.abs(S2f.astype(float) - m.predict(Sf.astype(float), Af.astype(float)))
    assert np.all(res <= m.eps), (res.max(axis=0), m.eps)  # every fresh transition inside F
    # the float64 floor alone would not do: the exact model's held-out residuals are float32 rounding
    old = np.maximum(m.meta["inflation"] * np.array(m.meta["max_residual"]),
                     1e-9 * np.maximum(1.0, np.abs(S2).max(axis=0)))
    assert np.any(res > old)


def test_float64_data_keeps_the_float64_floor():
    d = collect(make("pendulum"), 4, seed=0)
    m = learn(d, card("pendulum"), backend="sparse", seed=0)
    assert not m.meta["float32_data"] and m.meta["eps_floor_relative"] == LearnConfig().eps_floor


# ---------------------------------------------------------------------------------------- poles
def test_denominators_and_the_sound_pole_check():
    x, y = symbol("x"), symbol("y")
    e = 2 * x + 3 / (x - sympy.Rational(3, 10)) + sympy.sin(y) / sympy.cos(x) ** 2
    assert set(denominators(e)) == {x - sympy.Rational(3, 10), sympy.cos(x)}
    assert vanishing_denominators(1 / (x - sympy.Rational(3, 10)), {"x": (0.0, 1.0)})
    assert not vanishing_denominators(1 / (x - sympy.Rational(3, 10)), {"x": (0.4, 1.0)})
    assert not vanishing_denominators(1 / sympy.cos(x), {"x": (-1.0, 1.0)})
    assert vanishing_denominators(1 / sympy.cos(x), {"x": (1.0, 2.0)})  # pi/2 inside
    # one enclosure of 1 + 0.5 sin + 0.5 cos over [-pi, pi] contains 0; the grid refinement proves it is not
    d = 1 + sympy.Rational(1, 2) * sympy.sin(x) + sympy.Rational(1, 2) * sympy.cos(x)
    assert eval_sympy(d, {x: Interval(-np.pi, np.pi)}).contains_zero()
    assert not vanishing_denominators(1 / d, {"x": (-np.pi, np.pi)})
    assert vanishing_denominators(1 / (x * y + 1), {"x": (-1.0, 1.0), "y": (0.5, 2.0)})  # x y = -1 inside


def test_pole_check_never_misses_a_sign_change():
    """Monte-Carlo soundness: a denominator that changes sign on a dense grid of the box is always reported."""
    rng = np.random.default_rng(0)
    x, y = symbol("x"), symbol("y")
    seen = 0
    for _ in range(150):
        a, b, c, k = rng.uniform(-1.5, 1.5, 4)
        den = a + b * sympy.sin(k * 3 * x) + c * x * y
        lo, hi = sorted(rng.uniform(-2, 2, 2))
        box = {"x": (lo, hi + 0.1), "y": (-1.0, 1.0)}
        gx, gy = np.meshgrid(np.linspace(*box["x"], 201), np.linspace(-1, 1, 201))
        v = sympy.lambdify([x, y], den)(gx, gy)
        if v.min() <= 0 <= v.max():
            seen += 1
            assert vanishing_denominators(1 / den, box), den
    assert seen > 20


def test_data_box_uses_finite_card_bounds():
    class C:
        state_clip_low = np.array([-1.0, -np.inf])
        state_clip_high = np.array([1.0, np.inf])
        action_low = np.array([-2.0])
        action_high = np.array([2.0])

    X = np.array([[0.0, -5.0, 0.5], [0.5, 3.0, -0.5]])
    assert data_box(X, ["a", "b", "u"], C(), 2) == {"a": (-1.0, 1.0), "b": (-5.0, 3.0), "u": (-2.0, 2.0)}


def test_drop_singular_terms_only_when_negligible():
    x = symbol("x")
    X = np.linspace(0.0, 1.0, 11)[:, None] + 0.05
    y = 2 * X[:, 0] + 1e-6 * np.cos(40 * X[:, 0])  # the rest's residual is 1e-6
    box = {"x": (0.0, 1.1)}
    e = 2 * x + sympy.Float(1e-12) / (x - sympy.Rational(1, 2))
    rest, dropped = drop_singular_terms(e, ["x"], X, X, y, box)
    assert rest == 2 * x and len(dropped) == 1
    assert drop_singular_terms(2 * x + sympy.Float(0.1) / (x - sympy.Rational(1, 2)), ["x"], X, X, y, box) is None


def _theta_gap(d) -> float:
    """A theta inside the data's range but between two data points (so 1/(theta - c) is finite on the data)."""
    th = np.sort(d.states[:, 0])
    k = int(np.argmax(np.diff(th)))
    return float(0.5 * (th[k] + th[k + 1]))


def _poled_operon(monkeypatch, coef: float, calls_with_pole):
    """Patch the operon fit: omega's increment gets ``coef / (theta - c)`` on the calls in ``calls_with_pole``."""
    real = op_mod.fit_operon_dim
    calls = []
    d = collect(make("pendulum"), 4, seed=0)
    c = sympy.Float(_theta_gap(d))

    def poled(X, y, names, cfg, seed, time_limit, **kw):
        calls.append(seed)
        e, stats = real(X, y, names, cfg, seed, time_limit, **kw)
        if names and len(calls) in calls_with_pole(len(calls)):
            e = e + sympy.Float(coef) / (symbol("theta") - c)
        return e, stats

    monkeypatch.setattr(op_mod, "fit_operon_dim", poled)
    return d, calls


def test_negligible_singular_term_is_dropped(monkeypatch):
    d, calls = _poled_operon(monkeypatch, 7.5e-16, lambda k: {2})
    m = learn(d, card("pendulum"), backend="operon", seed=0, config=LearnConfig(operon=TINY))
    info = m.meta["dims"][1]
    assert info["backend"] == "operon" and info["refits"] == 0 and len(info["dropped_singular_terms"]) == 1
    assert not any(isinstance(p, sympy.Pow) and p.exp < 0 for p in sympy.preorder_traversal(m.exprs[1]))
    assert m.meta["vanishing_denominators"] == {}


def test_pole_in_the_data_box_is_refitted(monkeypatch, caplog):
    d, calls = _poled_operon(monkeypatch, 0.5, lambda k: {2})
    with caplog.at_level(logging.WARNING, logger="velm.model.learn"):
        m = learn(d, card("pendulum"), backend="operon", seed=0, config=LearnConfig(operon=TINY))
    info = m.meta["dims"][1]
    assert info["refits"] == 1 and info["backend"] == "operon" and info["rejected_poles"][0]["backend"] == "operon"
    assert len(calls) == 3 and "may vanish" in caplog.text
    assert not vanishing_denominators(m.exprs[1], {k: tuple(v) for k, v in m.meta["box"].items()})


def test_pole_every_operon_refit_falls_back_to_sparse(monkeypatch):
    d, calls = _poled_operon(monkeypatch, 0.5, lambda k: {k} if k >= 2 else set())
    m = learn(d, card("pendulum"), backend="operon", seed=0, config=LearnConfig(operon=TINY))
    info = m.meta["dims"][1]
    assert info["backend"] == "sparse" and info["refits"] == TINY.max_refits + 1
    assert m.meta["dims"][0]["backend"] == "operon"


def test_pole_without_fallback_is_kept_only_with_a_warning(monkeypatch, caplog):
    d, calls = _poled_operon(monkeypatch, 0.5, lambda k: {k} if k >= 2 else set())
    with caplog.at_level(logging.WARNING, logger="velm.model.learn"):
        m = learn(d, card("pendulum"), backend="operon", seed=0, config=LearnConfig(operon=TINY, fallback=False))
    assert list(m.meta["vanishing_denominators"]) == ["omega"]
    assert m.meta["dims"][1]["vanishing_denominators"] and "every fit has a denominator" in caplog.text


def test_sparse_fit_with_a_pole_in_the_box_moves_to_the_next_rung(monkeypatch):
    """The learner checks sparse's rational fits on the box too (sparse itself checks only the sample)."""
    real = learn_mod.fit_sparse
    d = collect(make("pendulum"), 4, seed=0)
    c = sympy.Float(_theta_gap(d))
    calls = []

    def poled(X, Y, names, n_state, cfg, rng, dims=None):
        calls.append(cfg.rational)
        fits = real(X, Y, names, n_state, cfg, rng, dims=dims)
        if cfg.rational:
            f = fits[1]
            fits[1] = SparseFit(f.increment + sympy.Float(0.5) / (symbol("theta") - c), "rational", f.selection,
                                f.n_terms + 1, f.val_rmse)
        return fits

    monkeypatch.setattr(learn_mod, "fit_sparse", poled)
    m = learn(d, card("pendulum"), backend="sparse", seed=0)
    assert calls == [True, False] and m.meta["dims"][1]["refits"] == 1 and m.meta["dims"][1]["backend"] == "sparse"
    assert m.meta["dims"][0]["refits"] == 0


# ---------------------------------------------------------------------------------------- operon budget
def test_operon_same_seed_same_expressions():
    d = collect(make("pendulum"), 2, seed=0)
    cfg = LearnConfig(operon=replace(OperonConfig.test_preset(), n_threads=1))
    m1 = learn(d, card("pendulum"), backend="operon", seed=3, config=cfg)
    m2 = learn(d, card("pendulum"), backend="operon", seed=3, config=cfg)
    assert [sympy.srepr(e) for e in m1.exprs] == [sympy.srepr(e) for e in m2.exprs]
    assert all(x["stopped_by"] in ("generations", "evaluations") for x in m1.meta["dims"])
    assert m1.meta["time_limit_hit"] is False


def test_operon_time_limit_is_reported(caplog):
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 3))
    y = np.sin(3 * X[:, 0]) * X[:, 1] / (2 + X[:, 2])
    cfg = OperonConfig(population_size=1000, generations=10_000, evaluation_budget=1e15, n_threads=1, time_limit=1.0)
    with caplog.at_level(logging.WARNING, logger="velm.model.operon"):
        _, stats = op_mod.fit_operon_dim(X, y, ["a", "b", "c"], cfg, seed=0, time_limit=1.0)
    assert stats["stopped_by"] == "time_limit" and stats["generations"] < cfg.generations
    assert "safety net" in caplog.text


def test_stop_reason_and_budget_split():
    cfg = OperonConfig(generations=10)
    assert stop_reason(10, 50, 0.1, cfg, 5, 100) == "generations"
    assert stop_reason(3, 100, 0.1, cfg, 5, 100) == "evaluations"
    assert stop_reason(3, 50, 5.0, cfg, 5, 100) == "time_limit"
    assert stop_reason(3, 50, 0.1, cfg, 5, 100) == "other"
    assert op_mod.evaluations_per_dim(cfg, 200, 2) == 1_000_000  # pyoperon's default for the pendulum
    assert op_mod.evaluations_per_dim(cfg, 4000, 4) == 120_000
