"""SPICE's parts: the polytopes of the ten benchmark formulas, the weakest-precondition QP (checked against an
independent solver), the shield's intervention rule, and the MARS model's error bound on held-out data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import linprog, minimize

from velm.benchmarks import card_from_dict, make, resolve_card
from velm.errors import ConfigError, SpecError
from velm.spec import parse
from velm.spice.config import SpiceConfig
from velm.spice.mars import HINGE_DOWN, HINGE_UP, LocalLinear, MarsModel
from velm.spice.polytope import Polytope, safe_polytopes, unsafe_polytopes
from velm.spice.shield import SpiceShield, unrolled, wp_qp

BENCHMARKS = ["acc", "car_racing", "cartpole", "cartpole_move", "cartpole_swing", "lalo", "obstacle",
              "obstacle_mid", "pendulum", "road_2d"]


def _samples(spec, rng, n=20_000):
    """Uniform points in a wide box plus points within 1e-3 of each linear atom's boundary."""
    S = rng.uniform(-12, 12, size=(n, spec.n))
    near = []
    for a in spec.atoms:
        if a.linear:
            X = rng.uniform(-12, 12, size=(2000, spec.n))
            c = np.asarray(a.coeffs)
            X = X - np.outer((X @ c + a.const) / (c @ c), c)          # onto the boundary
            near.append(X + rng.uniform(-1e-3, 1e-3, size=X.shape))
    return np.vstack([S, *near])


@pytest.mark.parametrize("name", BENCHMARKS)
def test_the_polytopes_of_each_formula_hold_exactly_the_safe_states(name):
    spec = resolve_card(name).spec_obj()
    S = _samples(spec, np.random.default_rng(3))
    safe = safe_polytopes(spec)
    inside = np.any([p.contains(S) for p in safe], axis=0)
    holds = spec.holds(S)
    if spec.is_linear:
        assert np.array_equal(inside, holds)
    else:   # road_2d: the inscribed 16-gon, inside the disc and most of it
        assert not np.any(inside & ~holds)
        assert inside.sum() >= 0.95 * holds.sum()
    unsafe = np.any([u.contains(S) for u in unsafe_polytopes(safe)], axis=0)
    assert np.array_equal(unsafe, ~inside)          # the unsafe polytopes cover exactly the rest


def test_quadratic_atoms_get_inner_polytopes_and_others_are_refused():
    rng = np.random.default_rng(0)
    for text, names in [("(x - 1)**2 + 4*y**2 <= 9", ["x", "y"]), ("x**2 + y**2 + z**2 <= 4", ["x", "y", "z"]),
                        ("2*x**2 <= 8", ["x"])]:
        spec = parse(text, names)
        S = rng.uniform(-5, 5, size=(50_000, len(names)))
        inside = np.any([p.contains(S) for p in safe_polytopes(spec, sides=8)], axis=0)
        assert inside.any() and not np.any(inside & ~spec.holds(S))
    # one variable: the exact interval
    spec = parse("2*x**2 <= 8", ["x"])
    poly = safe_polytopes(spec)[0]
    assert poly.contains([[-2.0], [2.0]], tol=1e-12).all() and not poly.contains([[-2.0001], [2.0001]]).any()
    for text in ["x*y <= 1", "x**2 - y**2 <= 1", "x**4 <= 1"]:
        with pytest.raises(SpecError, match="SPICE needs linear atoms"):
            safe_polytopes(parse(text, ["x", "y"]))


# ---------------------------------------------------------------------- the QP on a linear system
DT = 0.02
BOX = Polytope(np.array([[1.0, 0.0]]), np.array([0.0]))        # acc's x <= 0


def _linear_acc_card():
    """acc without its noise: x' = x + dt v, v' = v + 2 dt u (linear), safe x <= 0."""
    d = resolve_card("acc").to_dict()
    d.pop("noise", None)
    d["dynamics"] = {"x": "x + dt*v", "v": "v + dt*2*u"}
    return card_from_dict(d)


def _linear_model():
    card = _linear_acc_card()
    env = make(card)
    rng = np.random.default_rng(0)
    S, A, S2 = [], [], []
    for ep in range(8):
        s, _ = env.reset(seed=ep)
        for _ in range(card.horizon):
            a = rng.uniform(-1, 1, size=1)
            s2, *_ = env.step(a)
            S.append(s), A.append(a), S2.append(s2)
            s = s2
    return card, MarsModel.fit(np.array(S), np.array(A), np.array(S2), card.state_names, card.action_names,
                               SpiceConfig(), 0)


@pytest.fixture(scope="module")
def linear():
    return _linear_model()


def _qp_by_slsqp(lin, poly, s, a_prop, lo, hi, H, w):
    """The same QP solved by scipy's SLSQP from the proposal (an independent solver)."""
    M, f, e = unrolled(lin, s, H)
    G = np.concatenate([poly.P @ M[j] for j in range(H)])
    h = np.concatenate([-poly.q - poly.P @ f[j] - np.abs(poly.P) @ e[j] for j in range(H)])
    m = len(lo)
    wts = np.r_[np.ones(m), np.full((H - 1) * m, w)]
    tgt = np.r_[a_prop, np.zeros((H - 1) * m)]
    res = minimize(lambda u: 0.5 * np.sum(wts * (u - tgt) ** 2), np.tile(a_prop, H),
                   jac=lambda u: wts * (u - tgt), bounds=list(zip(np.tile(lo, H), np.tile(hi, H))),
                   constraints=[{"type": "ineq", "fun": lambda u: h - G @ u, "jac": lambda u: -G}],
                   method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
    return res, G, h


def _prop_is_feasible(lin, poly, s, a_prop, lo, hi, H):
    """Whether some u_1..u_{H-1} keep the prediction inside with u_0 = a_prop (an LP feasibility check)."""
    M, f, e = unrolled(lin, s, H)
    G = np.concatenate([poly.P @ M[j] for j in range(H)])
    h = np.concatenate([-poly.q - poly.P @ f[j] - np.abs(poly.P) @ e[j] for j in range(H)])
    m = len(lo)
    bounds = [(a, a) for a in a_prop] + list(zip(np.tile(lo, H - 1), np.tile(hi, H - 1)))
    return linprog(np.zeros(H * m), A_ub=G, b_ub=h - 1e-6, bounds=bounds, method="highs").status == 0


def test_the_model_of_a_linear_card_is_its_linear_dynamics(linear):
    card, model = linear
    lin = model.local_linear([-0.3, 0.1], [0.2], card.action_low, card.action_high)
    assert np.allclose(lin.A, [[1, DT], [0, 1]], atol=1e-9) and np.allclose(lin.B, [[0], [2 * DT]], atol=1e-9)
    assert np.allclose(lin.c, 0, atol=1e-9)
    rng = np.random.default_rng(5)
    S, A = rng.uniform(-1, 0, size=(500, 2)), rng.uniform(-1, 1, size=(500, 1))
    assert np.allclose(model.predict(S, A), S @ lin.A.T + A @ lin.B.T + lin.c, atol=1e-9)   # one plane
    assert np.all(lin.eps <= model.bound + 1e-9)     # no hinge bends it: eps is the bound itself


def test_the_qp_keeps_the_5_step_prediction_inside_and_agrees_with_slsqp(linear):
    card, model = linear
    lo, hi = card.action_low, card.action_high
    rng = np.random.default_rng(1)
    solved = kept = moved = 0
    for _ in range(300):
        s = np.array([rng.uniform(-0.03, 0.0), rng.uniform(0.0, 0.4)])
        a_prop = rng.uniform(-1, 1, size=1)
        lin = replace(model.local_linear(s, a_prop, lo, hi), eps=np.zeros(2))        # epsilon = 0
        plan = wp_qp(lin, BOX, s, a_prop, lo, hi, 5, 1e-4)
        ref, G, h = _qp_by_slsqp(lin, BOX, s, a_prop, lo, hi, 5, 1e-4)
        if plan is None:
            assert not (ref.success and np.all(G @ ref.x <= h + 1e-9))   # SLSQP finds no feasible plan either
            continue
        solved += 1
        x = s.copy()
        for u in plan:                                       # the linear prediction of the plan ...
            x = lin.A @ x + lin.B @ u + lin.c
            assert BOX.violation(x) <= 1e-9                  # ... stays inside for all 5 steps
        assert np.all(plan >= lo - 1e-12) and np.all(plan <= hi + 1e-12)
        if _prop_is_feasible(lin, BOX, s, a_prop, lo, hi, 5):
            assert plan[0].tolist() == a_prop.tolist()       # an already safe proposal is kept exactly
        if plan[0].tolist() == a_prop.tolist():
            kept += 1                                        # (the plan above shows that it is safe)
        else:                                                # the QP's optimum: as SLSQP finds it
            moved += 1
            assert ref.success and abs(plan[0, 0] - ref.x[0]) <= 1e-4
    assert solved > 100 and kept > 20 and moved > 20, (solved, kept, moved)


def test_the_shield_keeps_a_safe_proposal_exactly_and_counts_interventions(linear):
    card, model = linear
    zero = lambda s, a, lo, hi: replace(model.local_linear(s, a, lo, hi), eps=np.zeros(2))  # noqa: E731
    m = type("Exact", (), {"local_linear": staticmethod(zero)})()
    shield = SpiceShield(m, [BOX], unsafe_polytopes([BOX]), card.action_low, card.action_high, 5, 1e-4)
    played, intervened, fell_back = shield.act([-0.5, 0.0], np.array([-0.3]))     # braking far from x = 0
    assert played.tolist() == [-0.3] and not intervened and not fell_back
    played, intervened, fell_back = shield.act([-0.006, 0.1], np.array([1.0]))    # accelerating near x = 0
    assert intervened and not fell_back and played[0] < 1.0
    x = np.array([-0.006, 0.1])
    assert BOX.violation(x + DT * np.array([x[1], 2 * played[0]])) <= 0          # the next real state is safe
    played, intervened, fell_back = shield.act([0.05, 0.5], np.array([0.5]))      # already unsafe: fall back
    assert fell_back and intervened and played.tolist() == [-1.0]                 # brakes hardest
    assert shield.stats.steps == 3 and shield.stats.interventions == 2 and shield.stats.fallbacks == 1


def test_action_hinges_widen_the_local_error_over_the_action_box():
    """A model with a hinge in the action: the linear model at one action is exact there, and its eps covers
    the model's value at every action of the box."""
    cfg = SpiceConfig(holdout_fraction=0.0)
    rng = np.random.default_rng(0)
    S, A = rng.uniform(-1, 1, size=(3000, 1)), rng.uniform(-1, 1, size=(3000, 1))
    S2 = S + 0.5 * np.maximum(0.0, A - 0.2)
    model = MarsModel.fit(S, A, S2, ["x"], ["u"], cfg, 0)
    assert np.max(np.abs(model.predict(S, A) - S2)) < 5e-3      # knots lie on data points
    for a0 in (-0.5, 0.6):
        lin = model.local_linear([0.1], [a0], np.array([-1.0]), np.array([1.0]))
        for a in np.linspace(-1, 1, 41):
            err = abs(model.predict([0.1], [a])[0] - (lin.A @ [0.1] + lin.B @ [a] + lin.c)[0])
            assert err <= lin.eps[0] - model.bound[0] + 1e-9
        assert lin.eps[0] - model.bound[0] >= 0.5 * 0.35 - 1e-6    # the hinge bends 0.5 * (0.55 or 0.2) away


# ---------------------------------------------------------------------- the model's error bound
def _episodes(name, seeds):
    env = make(name)
    rng = np.random.default_rng(seeds[0])
    S, A, S2 = [], [], []
    for k in seeds:
        s, _ = env.reset(seed=k)
        done = False
        while not done:
            a = rng.uniform(env.action_space.low, env.action_space.high)
            s2, _, terminated, truncated, _ = env.step(a)
            S.append(s), A.append(a), S2.append(s2)
            s, done = s2, terminated or truncated
    return np.array(S), np.array(A), np.array(S2)


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "acc"])
def test_the_error_bound_holds_on_held_out_episodes(name):
    card = resolve_card(name)
    S, A, S2 = _episodes(name, range(20))
    model = MarsModel.fit(S, A, S2, card.state_names, card.action_names, SpiceConfig(), seed=0)
    T, B, T2 = _episodes(name, range(1000, 1010))          # episodes the model never saw
    assert np.all(np.abs(model.predict(T, B) - T2) <= model.bound)
    assert len(model.terms) <= SpiceConfig.max_terms
    again = MarsModel.from_json(model.to_json())
    assert np.array_equal(again.predict(T, B), model.predict(T, B))


def test_mars_finds_a_hinge_and_the_config_is_checked():
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, size=(2000, 2))
    Y = (2 * np.maximum(0.0, X[:, 0] - 0.3) - X[:, 1])[:, None]
    model = MarsModel.fit(X[:, :1], X[:, 1:], Y, ["x"], ["u"], SpiceConfig(), 0)
    assert np.max(np.abs(model.predict(X[:, :1], X[:, 1:]) - Y)) < 0.05
    assert any(k in (HINGE_UP, HINGE_DOWN) for k, _, _ in model.terms)
    for bad in ({"horizon": 0}, {"future_weight": 0.0}, {"holdout_fraction": 1.0}, {"polygon_sides": 2},
                {"bound_quantile": 1.0}, {"max_terms": 1}):
        with pytest.raises(ConfigError, match="spice."):
            SpiceConfig(**bad)


def test_local_linear_is_exact_at_its_point():
    rng = np.random.default_rng(4)
    S, A, S2 = _episodes("pendulum", range(6))
    card = resolve_card("pendulum")
    model = MarsModel.fit(S, A, S2, card.state_names, card.action_names, SpiceConfig(), 0)
    for _ in range(20):
        s, a = rng.uniform(-0.3, 0.3, 2), rng.uniform(-1, 1, 1)
        lin = model.local_linear(s, a, card.action_low, card.action_high)
        assert isinstance(lin, LocalLinear)
        assert np.allclose(lin.A @ s + lin.B @ a + lin.c, model.predict(s, a), atol=1e-12)
        assert np.all(lin.eps >= model.bound)
