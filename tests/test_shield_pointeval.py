"""Soundness of the shield's point enclosure of F(s, a), against 200-bit ball arithmetic (python-flint)."""

from fractions import Fraction

import flint
import numpy as np
import pytest
import sympy
from hypothesis import given, settings
from hypothesis import strategies as st

import velm.benchmarks as vb
from velm.model import SymbolicModel
from velm.rounding import enclose_rational
from velm.shield.pointeval import PointEnclosure

flint.ctx.prec = 200


def arb_eval(e: sympy.Expr, env: dict) -> "flint.arb":
    """Evaluate a sympy expression in ball arithmetic (exact rationals, exact double inputs)."""
    if e in env:
        return env[e]
    if isinstance(e, sympy.Rational):
        return flint.arb(int(e.p)) / int(e.q)
    if isinstance(e, sympy.Float):
        p, q = sympy.Rational(e).as_numer_denom()
        return flint.arb(int(p)) / int(q)
    if e == sympy.pi:
        return flint.arb.pi()
    if isinstance(e, sympy.Add):
        out = flint.arb(0)
        for a in e.args:
            out = out + arb_eval(a, env)
        return out
    if isinstance(e, sympy.Mul):
        out = flint.arb(1)
        for a in e.args:
            out = out * arb_eval(a, env)
        return out
    if isinstance(e, sympy.Pow):
        base = arb_eval(e.args[0], env)
        ex = e.args[1]
        if ex == sympy.Rational(1, 2):
            return base.sqrt()
        return base ** int(ex)
    fns = {sympy.sin: "sin", sympy.cos: "cos", sympy.exp: "exp", sympy.tanh: "tanh", sympy.log: "log"}
    if type(e) in fns:
        return getattr(arb_eval(e.args[0], env), fns[type(e)])()
    if isinstance(e, sympy.Abs):
        return abs(arb_eval(e.args[0], env))
    if isinstance(e, (sympy.Max, sympy.Min)):
        vals = [arb_eval(x, env) for x in e.args]
        out = vals[0]
        for v in vals[1:]:
            big, small = (out, v) if out > v else (v, out) if v > out else (None, None)
            if big is None:
                out = out.union(v)
            else:
                out = big if isinstance(e, sympy.Max) else small
        return out
    raise TypeError(type(e))


def exact_env(model, s, a):
    return {sym: flint.arb(float(v)) for sym, v in zip(model.symbols, [*s, *a])}


def check_sound(model, pe, s, a, batch_lo=None, batch_hi=None):
    lo, hi = pe.enclose_f(s, a)
    env = exact_env(model, s, a)
    for k, e in enumerate(model.exprs):
        v = arb_eval(e, env)
        assert flint.arb(lo[k]) <= v and v <= flint.arb(hi[k]), (k, lo[k], hi[k], v)
        if batch_lo is not None:
            assert flint.arb(float(batch_lo[k])) <= v and v <= flint.arb(float(batch_hi[k]))


MODELS = ["pendulum", "cartpole", "lalo", "obstacle"]


@pytest.mark.parametrize("compiled", [True, False], ids=["reach kernel", "interpreter"])
@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_enclosure_contains_exact_value(name, compiled, data):
    card = vb.card(name)
    model = card.true_model(eps=0.0)
    pe = _cached(name, compiled)
    assert pe.compiled == compiled
    n, m = model.n_state, model.n_action
    fl = st.floats(-3.0, 3.0, allow_nan=False, allow_subnormal=False)
    s = [data.draw(fl) for _ in range(n)]
    a = [data.draw(fl) for _ in range(m)]
    blo, bhi = pe.batch(np.array([s]), np.array([a]))
    check_sound(model, pe, s, a, blo[0], bhi[0])


_CACHE: dict = {}


def _cached(name, compiled):
    if (name, compiled) not in _CACHE:
        _CACHE[name, compiled] = PointEnclosure(vb.card(name).true_model(eps=0.0), compiled=compiled)
    return _CACHE[name, compiled]


def test_exotic_functions_are_enclosed():
    names = ["x", "y"]
    exprs = ["exp(x) - tanh(y)*sqrt(abs(x) + 1/3) + 1/(y**2 + 0.7) - x**3*y**5 + max(x, y)*min(x, 2*y)",
             "log(x**2 + 1.1) + sin(3.14159*x)**2 + cos(y)**4 - 7/x"]
    model = SymbolicModel(names, ["u"], [exprs[0] + " + u", exprs[1]], eps=0.0)
    pe = PointEnclosure(model)
    assert not pe.compiled      # sqrt, tanh, log, abs, min, max: the interpreters
    rng = np.random.default_rng(3)
    for _ in range(200):
        s = rng.uniform(-2, 2, 2)
        a = rng.uniform(-1, 1, 1)
        env = exact_env(model, s, a)
        lo, hi = pe.enclose_f(s, a)
        blo, bhi = pe.batch(s[None], a[None])
        for k, e in enumerate(model.exprs):
            v = arb_eval(e, env)
            assert flint.arb(lo[k]) <= v and v <= flint.arb(hi[k]), (k, s, a)
            assert flint.arb(float(blo[0, k])) <= v and v <= flint.arb(float(bhi[0, k])), (k, s, a)
            assert hi[k] - lo[k] <= 1e-9 * max(1.0, abs(lo[k]))  # tight, not merely sound


def test_naive_evaluation_would_be_caught():
    """The oracle has teeth: the plain double result is outside the exact value at many points."""
    model = vb.card("cartpole").true_model()
    rng = np.random.default_rng(0)
    misses = 0
    for _ in range(100):
        s = rng.uniform(-1, 1, 4)
        a = rng.uniform(-10, 10, 1)
        p = model.predict(s, a)
        env = exact_env(model, s, a)
        for k, e in enumerate(model.exprs):
            v = arb_eval(e, env)
            if not (flint.arb(float(p[k])) <= v <= flint.arb(float(p[k]))):
                misses += 1
    assert misses > 50


@pytest.mark.parametrize("compiled", [True, False])
def test_eps_and_clip_are_applied(compiled):
    model = SymbolicModel(["x"], ["u"], ["x + u"], eps=0.25)
    pe = PointEnclosure(model, state_clip=(np.array([-1.0]), np.array([1.0])), compiled=compiled)
    assert pe.compiled == compiled
    lo, hi = pe([0.5], [0.5])
    assert lo[0] <= 0.75 and hi[0] == 1.0 and lo[0] > 0.74
    lo, hi = pe([0.0], [0.1])
    assert lo[0] <= -0.15 and hi[0] >= 0.35 and hi[0] - lo[0] < 0.5 + 1e-12
    blo, bhi = pe.batch(np.array([[0.0]]), np.array([[0.1]]))
    assert blo[0, 0] <= -0.15 and bhi[0, 0] >= 0.35


@pytest.mark.parametrize("compiled", [True, False])
def test_division_by_interval_with_zero_gives_no_information(compiled):
    model = SymbolicModel(["x"], ["u"], ["1/x + u"], eps=0.0)
    pe = PointEnclosure(model, compiled=compiled)
    lo, hi = pe([0.0], [0.0])
    assert lo[0] == -np.inf and hi[0] == np.inf
    blo, bhi = pe.batch(np.zeros((1, 1)), np.zeros((1, 1)))
    assert blo[0, 0] == -np.inf and bhi[0, 0] == np.inf


@given(st.integers(-10**30, 10**30), st.integers(1, 10**30))
def test_rational_enclosure(p, q):
    lo, hi = enclose_rational(Fraction(p, q))
    assert Fraction(lo) <= Fraction(p, q) <= Fraction(hi)
    assert hi == lo or np.nextafter(lo, np.inf) == hi


@pytest.mark.parametrize("clip", [False, True])
def test_the_compiled_bounds_finish_f_exactly_as_the_list_path(clip):
    """The one-call compiled bounds (f, eps, NaN, clip) give the very doubles of the list steps applied to the
    kernel's enclosure of f."""
    from velm.rounding import down, up

    model = vb.card("cartpole").true_model(eps=0.01)
    state_clip = (np.full(4, -0.5), np.full(4, 0.5)) if clip else None
    pe = PointEnclosure(model, state_clip=state_clip, compiled=True)
    rng = np.random.default_rng(11)
    for _ in range(200):
        s, a = rng.uniform(-1, 1, 4).tolist(), rng.uniform(-10, 10, 1).tolist()
        flo, fhi = pe.enclose_f(s, a)
        lo = [down(x - e) if e else x for x, e in zip(flo, pe.eps)]
        hi = [up(x + e) if e else x for x, e in zip(fhi, pe.eps)]
        if clip:
            lo = [min(max(x, -0.5), 0.5) for x in lo]
            hi = [min(max(x, -0.5), 0.5) for x in hi]
        assert pe.bounds(s, a) == (lo, hi)
