"""Taylor-model operations: at random domain points the exact (arb, 200 bits) value of the function lies
within polynomial + remainder."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from arb_oracle import arb_eval, poly_arb as _poly_arb  # noqa: E402

from velm.errors import ExpressionError  # noqa: E402
from velm.expr import parse_arith, symbol  # noqa: E402
from velm.reach.program import compile_program, run_interval, run_tm  # noqa: E402
from velm.reach.tm import TM, basis  # noqa: E402
from velm.interval import Interval  # noqa: E402

ctx.prec = 200


def _within(Bs, t: TM, i: int, z: np.ndarray, exact: arb) -> bool:
    """Is exact - p(z) certainly not outside [-rad, rad]?"""
    d = exact - _poly_arb(Bs, t.coef[i], z)
    r = arb(float(t.rad[i]))
    return not (d > r or d < -r)


def _random_tm(Bs, rng, B: int, scale: float, rad: float, const: float = 0.0) -> TM:
    c = rng.normal(size=(B, Bs.N)) * scale / (1 + Bs.deg) ** 2
    c[:, 0] += const
    return TM(c, np.full(B, rad))


def _points(rng, n: int, P: int) -> np.ndarray:
    z = rng.uniform(-1, 1, size=(P, n))
    z[0] = 1.0
    z[1] = -1.0
    return z


def _hidden(rng, t: TM, B: int) -> np.ndarray:
    """A remainder value inside [-rad, rad] for the 'true' function p + delta (endpoints included)."""
    return t.rad * rng.choice([-1.0, 1.0, 0.3], size=B)


@pytest.mark.parametrize("n,k", [(1, 4), (2, 3), (3, 4), (4, 5)])
@pytest.mark.parametrize("op", ["add", "sub", "mul", "scale", "sin", "cos", "exp", "recip", "pow3", "clip", "sweep"])
def test_tm_ops_enclose_exact(n, k, op):
    rng = np.random.default_rng(hash((n, k, op)) % 2**32)
    Bs = basis(n, k)
    B = 6
    a = _random_tm(Bs, rng, B, 0.4, 1e-3, const=rng.uniform(-2, 2))
    b = _random_tm(Bs, rng, B, 0.4, 2e-4, const=rng.uniform(-1, 1))
    da, db = _hidden(rng, a, B), _hidden(rng, b, B)
    third = Interval.from_rational(1, 3)
    if op == "recip":
        a = TM(a.coef.copy(), a.rad)
        a.coef[:, 0] = 3.0  # keep the range away from 0
    if op == "add":
        out = Bs.add(a, b)
    elif op == "sub":
        out = Bs.sub(a, b)
    elif op == "mul":
        out = Bs.mul(a, b)
    elif op == "scale":
        out = Bs.scale_interval(a, third)
    elif op in ("sin", "cos"):
        out = Bs.sin_cos(a, op)
    elif op == "exp":
        out = Bs.exp(a)
    elif op == "recip":
        out, bad = Bs.reciprocal(a)
        assert not bad.any()
    elif op == "pow3":
        out = Bs.ipow(a, 3)
    elif op == "clip":
        out = Bs.clip(a, -0.5, 0.8)
    else:
        out = Bs.sweep(a, 0.05)
    for z in _points(rng, n, 8):
        for i in range(B):
            A = _poly_arb(Bs, a.coef[i], z) + arb(float(da[i]))
            Bv = _poly_arb(Bs, b.coef[i], z) + arb(float(db[i]))
            exact = {
                "add": lambda: A + Bv, "sub": lambda: A - Bv, "mul": lambda: A * Bv,
                "scale": lambda: A / 3, "sin": lambda: A.sin(), "cos": lambda: A.cos(), "exp": lambda: A.exp(),
                "recip": lambda: 1 / A, "pow3": lambda: A**3, "sweep": lambda: A,
                "clip": lambda: arb(-0.5) if A < -0.5 else (arb(0.8) if A > 0.8 else A),
            }[op]()
            if op == "clip" and not (A < -0.5 or A > 0.8 or (A > -0.5 and A < 0.8)):
                continue  # ball straddles a clip bound: undecidable at this precision
            assert _within(Bs, out, i, z, exact), (op, n, k, i, z)


def test_range_encloses_values():
    rng = np.random.default_rng(5)
    Bs = basis(3, 4)
    t = _random_tm(Bs, rng, 10, 1.0, 0.01, const=0.5)
    r = Bs.range(t)
    z = rng.uniform(-1, 1, (2000, 3))
    vals = np.stack([Bs.eval_poly(t.coef[i], z) for i in range(10)])
    assert np.all(vals >= r.lo[:, None] + t.rad[:, None]) and np.all(vals <= r.hi[:, None] - t.rad[:, None])


def test_reciprocal_flags_vanishing_denominator():
    Bs = basis(2, 4)
    t = TM(np.zeros((2, Bs.N)), np.zeros(2))
    t.coef[:, 0] = [0.05, 2.0]
    t.coef[:, Bs.linear_index[0]] = [0.1, 0.1]
    _, bad = Bs.reciprocal(t)
    assert bad.tolist() == [True, False]


PROGRAMS = [
    "0.1*x**2 + sin(x)*cos(y) - 3/(2 + y)",
    "x + 0.02*(2.4525*sin(x) + 3.0*y)",
    "(10*y/11 + x**2*sin(x)/22)*cos(x) - 49*sin(x)/5",
    "exp(-x)*y - x*y**3 + 1/(4/3 - cos(x)**2/11)",
]


@pytest.mark.parametrize("text", PROGRAMS)
def test_compiled_program_encloses_arb(text):
    x, y = symbol("x"), symbol("y")
    e = parse_arith(text, ["x", "y"])
    prog = compile_program([e], [x, y])
    Bs = basis(2, 4)
    rng = np.random.default_rng(11)
    B = 4
    cx = np.zeros((B, Bs.N))
    cy = np.zeros((B, Bs.N))
    cx[:, 0] = rng.uniform(-1, 1, B)
    cy[:, 0] = rng.uniform(-1, 1, B)
    cx[:, Bs.linear_index[0]] = rng.uniform(0.01, 0.3, B)
    cy[:, Bs.linear_index[1]] = rng.uniform(0.01, 0.3, B)
    cx[:, Bs.linear_index[1]] = 0.05
    (out,), bad = run_tm(prog, Bs, [TM(cx, np.zeros(B)), TM(cy, np.zeros(B))], (B,))
    assert not bad.any()
    f = sympy.lambdify([x, y], e, modules=[{"sin": lambda a: a.sin(), "cos": lambda a: a.cos(),
                                             "exp": lambda a: a.exp()}])
    for z in _points(rng, 2, 10):
        for i in range(B):
            X = _poly_arb(Bs, cx[i], z)
            Y = _poly_arb(Bs, cy[i], z)
            exact = arb_eval(e, {x: X, y: Y})
            assert _within(Bs, out, i, z, exact), (text, i, z)
    # interval run of the same program encloses the TM's range points too
    iv, _ = run_interval(prog, [Bs.range(TM(cx, np.zeros(B))), Bs.range(TM(cy, np.zeros(B)))])
    z = rng.uniform(-1, 1, (200, 2))
    for i in range(B):
        vals = Bs.eval_poly(out.coef[i], z)
        assert np.all(vals >= iv[0].lo[i] - out.rad[i] - 1e-12) and np.all(vals <= iv[0].hi[i] + out.rad[i] + 1e-12)
    del f


def test_compile_rejects_unsupported_and_shares_subexpressions():
    x, y = symbol("x"), symbol("y")
    with pytest.raises(ExpressionError):
        compile_program([sympy.tanh(x)], [x, y])
    with pytest.raises(ExpressionError):
        compile_program([sympy.sqrt(x)], [x, y])
    e1 = sympy.sin(x) * y + sympy.cos(x)
    e2 = sympy.sin(x) * y - 1
    prog = compile_program([e1, e2], [x, y])
    assert sum(op.code == "sin" for op in prog.ops) == 1


def test_gamma_bound_monotone():
    from velm.reach.tm import gamma

    assert gamma(1) > 2.0**-53 and gamma(10) > 10 * 2.0**-53 and gamma(10) < 11 * 2.0**-53
    assert math.isfinite(gamma(10**6))


def test_mul_remainder_terms_are_needed():
    """At the vertex z = 1 with positive linear coefficients the cross term r_a * |b| is attained exactly,
    so any under-estimate of it is caught."""
    Bs = basis(3, 4)
    a = TM(np.zeros((1, Bs.N)), np.array([0.01]))
    a.coef[0, 0] = 0.5
    b = TM(np.zeros((1, Bs.N)), np.array([0.002]))
    b.coef[0, Bs.linear_index] = [0.2, 0.3, 0.4]
    b.coef[0, 0] = 1.0
    out = Bs.mul(a, b)
    z = np.ones(3)
    exact = (arb(0.5) + arb(0.01)) * (_poly_arb(Bs, b.coef[0], z) + arb(0.002))
    assert _within(Bs, out, 0, z, exact)
    d = exact - _poly_arb(Bs, out.coef[0], z)
    assert float(d.mid()) > 0.9 * float(out.rad[0])  # the bound is nearly attained: no slack to hide errors


@pytest.mark.parametrize("op", ["sin", "cos", "exp", "recip"])
def test_reduced_expansion_order_for_small_arguments_is_sound(op):
    """Arguments with a tiny non-constant part use a lower expansion order (fewer products)."""
    rng = np.random.default_rng(3)
    Bs = basis(3, 5)
    a = _random_tm(Bs, rng, 4, 3e-4, 1e-9, const=1.3)
    assert Bs._order(Bs.nonconst_range(TM(np.where(Bs.nonconst, a.coef, 0.0), a.rad)).mag()) < Bs.k
    da = _hidden(rng, a, 4)
    out = {"sin": lambda: Bs.sin_cos(a, "sin"), "cos": lambda: Bs.sin_cos(a, "cos"), "exp": lambda: Bs.exp(a),
           "recip": lambda: Bs.reciprocal(a)[0]}[op]()
    for z in _points(rng, 3, 6):
        for i in range(4):
            A = _poly_arb(Bs, a.coef[i], z) + arb(float(da[i]))
            exact = {"sin": A.sin, "cos": A.cos, "exp": A.exp, "recip": lambda: 1 / A}[op]()
            assert _within(Bs, out, i, z, exact)


def test_linear_head_program_encloses_arb():
    """The exact-rational linear part applied as one matrix product, plus the nonlinear rest, with input
    remainders."""
    from velm.reach.program import run_tm_stacked

    x, y, u = symbol("x"), symbol("y"), symbol("u")
    exprs = [parse_arith(t, ["x", "y", "u"]) for t in
             ("x + 0.02*y + 0.1", "y - 0.3*x + 0.06*u + 0.049*sin(x) - x*y/7", "0.5*u")]
    prog = compile_program(exprs, [x, y, u], linear_head=True)
    assert prog.rest[0] == -1 and prog.rest[2] == -1 and prog.rest[1] >= 0
    Bs = basis(3, 4)
    rng = np.random.default_rng(12)
    S = 5
    coef = rng.normal(size=(S, 3, Bs.N)) * 0.2 / (1 + Bs.deg) ** 2
    rad = np.abs(rng.normal(size=(S, 3))) * 1e-3
    out, orad, bad = run_tm_stacked(prog, Bs, coef, rad)
    assert out.shape == (S, 3, Bs.N) and not bad.any()
    for z in _points(rng, 3, 6):
        for s in range(S):
            d = rad[s] * rng.choice([-1.0, 1.0], 3)
            X, Y, V = (_poly_arb(Bs, coef[s, i], z) + arb(float(d[i])) for i in range(3))
            env = {x: X, y: Y, u: V}
            for i, e in enumerate(exprs):
                exact = arb_eval(e, env)
                assert _within(Bs, TM(out[:, i], orad[:, i]), s, z, exact), (i, s)


@pytest.mark.parametrize("n,k", [(2, 4), (4, 4), (3, 5)])
def test_power_table_encloses_exact_powers(n, k):
    """Every F^j of the shared power table (the intrinsics' series) encloses the arb power of F + delta,
    for both product paths (0/1 matrices for small bases, gathers otherwise)."""
    rng = np.random.default_rng(10 * n + k)
    Bs = basis(n, k)
    B = 5
    F = _random_tm(Bs, rng, B, 0.9, 3e-4)
    F.coef[:, 0] = 0.0
    dF = _hidden(rng, F, B)
    P, pr, S = Bs.power_table(F, k)
    assert np.all(S >= np.abs(P).sum(-1) * (1 - 1e-15))
    for z in _points(rng, n, 6):
        for i in range(B):
            A = _poly_arb(Bs, F.coef[i], z) + arb(float(dF[i]))
            for j in range(k):
                tj = TM(P[:, j], pr[:, j])
                assert _within(Bs, tj, i, z, A ** (j + 1)), (n, k, i, j)


def test_power_table_cross_terms_are_attained():
    """F linear with positive coefficients and remainder +r at z = 1: (a + r)^j - a^j is attained, so an
    under-estimated cross term of any power fails."""
    Bs = basis(3, 4)
    F = TM(np.zeros((1, Bs.N)), np.array([0.05]))
    F.coef[0, Bs.linear_index] = [0.2, 0.3, 0.1]
    P, pr, _ = Bs.power_table(F, 4)
    z = np.ones(3)
    A = _poly_arb(Bs, F.coef[0], z) + arb(0.05)
    for j in range(4):
        assert _within(Bs, TM(P[:, j], pr[:, j]), 0, z, A ** (j + 1)), j
        d = A ** (j + 1) - _poly_arb(Bs, P[0, j], z)
        assert float(d.mid()) > 0.9 * float(pr[0, j])  # nearly attained: no slack to hide a missing term
