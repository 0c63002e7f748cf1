"""The Taylor-model kernels of velm.reach.jit, one operation at a time: at random domain points the exact
(arb, 200 bits) value of the function lies within polynomial + remainder, and every remainder is at least
the numpy reference's round-to-nearest value of the same error terms (tests/reference_tm.py, one-sided)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from arb_oracle import arb_eval, poly_arb as _poly_arb  # noqa: E402

import kernel_tm as kt  # noqa: E402
from reference_tm import TM, reference_basis, run_tm_stacked  # noqa: E402
from velm.errors import ExpressionError  # noqa: E402
from velm.expr import parse_arith, symbol  # noqa: E402
from velm.reach import jit  # noqa: E402
from velm.reach.program import compile_program  # noqa: E402
from velm.reach.tm import SERIES_TOL, basis  # noqa: E402
from velm.rounding import U, gamma  # noqa: E402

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


_X, _Y = symbol("x"), symbol("y")
#: the ops that run inside the program kernel: a one-op program over the state x and the action y
_PROGRAM_OPS = {"pow3": "x**3", "scale": "x*y/3", "add": "x*y + x**2", "addc": "sin(x + 1/3)"}


def _program(op):
    text = "x" if op == "sweep" else _PROGRAM_OPS[op]
    return compile_program([parse_arith(text, ["x", "y"])], [_X, _Y], linear_head=True)


def _kernel(Bs, op, a, b):
    if op == "mul":
        return kt.mul(Bs, a, b)
    if op in ("sin", "cos"):
        return kt.sin_cos(Bs, a, op)
    if op == "exp":
        return kt.exp(Bs, a)
    if op == "recip":
        out, bad = kt.reciprocal(Bs, a)
        assert not bad.any()
        return out
    if op == "clip":
        return kt.clip(Bs, a, -0.5, 0.8)
    # the ops inside the program kernel (sweep: the identity program, its linear head and the cutoff)
    c, r, bad, *_ = kt.run_program(_program(op), Bs, np.stack([a.coef, b.coef], 1), np.stack([a.rad, b.rad], 1), 1,
                                   0.05 if op == "sweep" else 0.0)
    assert not bad.any()
    return TM(c[:, 0], r[:, 0])


def _reference(R, op, a, b):
    """The reference's result of the same op for one element (B = 1: the kernels' per-element choices)."""
    if op == "mul":
        return R.mul(a, b)
    if op in ("sin", "cos"):
        return R.sin_cos(a, op)
    if op == "exp":
        return R.exp(a)
    if op == "recip":
        return R.reciprocal(a)[0]
    if op == "clip":
        return R.clip(a, -0.5, 0.8)
    c, r, _ = run_tm_stacked(_program(op), R, np.stack([a.coef, b.coef], 1), np.stack([a.rad, b.rad], 1))
    out = TM(c[:, 0], r[:, 0])
    return R.sweep(out, 0.05) if op == "sweep" else out


EXACT = {
    "mul": lambda A, B: A * B, "scale": lambda A, B: A * B / 3, "sin": lambda A, B: A.sin(),
    "cos": lambda A, B: A.cos(), "exp": lambda A, B: A.exp(), "recip": lambda A, B: 1 / A,
    "pow3": lambda A, B: A**3, "sweep": lambda A, B: A, "add": lambda A, B: A * B + A * A,
    "addc": lambda A, B: (A + arb(1) / 3).sin(),
    "clip": lambda A, B: arb(-0.5) if A < -0.5 else (arb(0.8) if A > 0.8 else A),
}


@pytest.mark.parametrize("n,k", [(1, 4), (2, 3), (3, 4), (4, 5)])
@pytest.mark.parametrize("op", list(EXACT))
def test_kernel_ops_enclose_arb_and_bound_the_reference(n, k, op):
    rng = np.random.default_rng(hash((n, k, op)) % 2**32)
    Bs = basis(n, k)
    R = reference_basis(n, k)
    B = 6
    a = _random_tm(Bs, rng, B, 0.4, 1e-3, const=rng.uniform(-2, 2))
    b = _random_tm(Bs, rng, B, 0.4, 2e-4, const=rng.uniform(-1, 1))
    da, db = _hidden(rng, a, B), _hidden(rng, b, B)
    if op == "recip":
        a.coef[:, 0] = 3.0  # keep the range away from 0
    out = _kernel(Bs, op, a, b)
    for i in range(B):
        ref = _reference(R, op, a[i:i + 1], b[i:i + 1])
        const_ref, const_out = not np.any(ref.coef[0, 1:]), not np.any(out.coef[i, 1:])
        same_shape = op != "clip" or const_ref == const_out
        if same_shape:  # (clip: both kept the TM or both took the constant hull)
            assert out.rad[i] >= ref.rad[0], (op, i, out.rad[i], ref.rad[0])
            if op != "clip":  # (the constant hull's midpoint moves with the range)
                assert np.allclose(out.coef[i], ref.coef[0], rtol=1e-12, atol=1e-15)
    for z in _points(rng, n, 8):
        for i in range(B):
            A = _poly_arb(Bs, a.coef[i], z) + arb(float(da[i]))
            Bv = _poly_arb(Bs, b.coef[i], z) + arb(float(db[i]))
            if op == "clip" and not (A < -0.5 or A > 0.8 or (A > -0.5 and A < 0.8)):
                continue  # ball straddles a clip bound: undecidable at this precision
            assert _within(Bs, out, i, z, EXACT[op](A, Bv)), (op, n, k, i, z)


def test_rounding_terms_are_kept_where_they_are_the_whole_bound():
    """Exact-zero input remainders and no truncation (order k, degree-1 factors): the product's and the series'
    remainders are then only their rounding terms (gamma sums), which the reference has too; a kernel that
    dropped them would fall to the additive floor, far below."""
    Bs = basis(2, 4)
    R = reference_basis(2, 4)
    a = TM(np.zeros((1, Bs.N)), np.zeros(1))
    a.coef[0, Bs.linear_index] = [0.3, 0.7]
    a.coef[0, 0] = 1.1
    b = TM(a.coef * 1.3, np.zeros(1))
    ref = R.mul(a, b)
    assert ref.rad[0] > 1e-17
    assert kt.mul(Bs, a, b).rad[0] >= ref.rad[0]
    F = TM(a.coef.copy(), np.zeros(1))
    F.coef[0, 0] = 0.0
    P, pr, _ = R.power_table(F, 3)
    assert pr[0, 1] > 1e-17
    for j in (2, 3):
        assert kt.power(Bs, F, j).rad[0] >= pr[0, j - 1]


def test_range_encloses_values():
    rng = np.random.default_rng(5)
    Bs = basis(3, 4)
    t = _random_tm(Bs, rng, 10, 1.0, 0.01, const=0.5)
    lo, hi = kt.tm_range(Bs, t)
    z = rng.uniform(-1, 1, (2000, 3))
    vals = np.stack([kt.eval_poly(Bs, t.coef[i], z) for i in range(10)])
    assert np.all(vals >= lo[:, None] + t.rad[:, None]) and np.all(vals <= hi[:, None] - t.rad[:, None])
    R = reference_basis(3, 4)
    ref = R.range(t)
    assert np.all(lo <= ref.lo) and np.all(hi >= ref.hi)


def test_reciprocal_flags_vanishing_denominator():
    Bs = basis(2, 4)
    t = TM(np.zeros((2, Bs.N)), np.zeros(2))
    t.coef[:, 0] = [0.05, 2.0]
    t.coef[:, Bs.linear_index[0]] = [0.1, 0.1]
    _, bad = kt.reciprocal(Bs, t)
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
    prog = compile_program([e], [x, y], linear_head=True)
    Bs = basis(2, 4)
    rng = np.random.default_rng(11)
    B = 4
    coef = np.zeros((B, 2, Bs.N))
    coef[:, :, 0] = rng.uniform(-1, 1, (B, 2))
    coef[:, 0, Bs.linear_index[0]] = rng.uniform(0.01, 0.3, B)
    coef[:, 1, Bs.linear_index[1]] = rng.uniform(0.01, 0.3, B)
    coef[:, 0, Bs.linear_index[1]] = 0.05
    oc, orad, bad, olo, ohi = kt.run_program(prog, Bs, coef, np.zeros((B, 2)), 1)
    assert not bad.any()
    out = TM(oc[:, 0], orad[:, 0])
    for z in _points(rng, 2, 10):
        for i in range(B):
            X = _poly_arb(Bs, coef[i, 0], z)
            Y = _poly_arb(Bs, coef[i, 1], z)
            assert _within(Bs, out, i, z, arb_eval(e, {x: X, y: Y})), (text, i, z)
            pz = _poly_arb(Bs, oc[i, 0], z)  # the polynomial's range
            assert not (pz < arb(float(olo[i, 0])) or pz > arb(float(ohi[i, 0])))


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
    assert gamma(1) > U and gamma(10) > 10 * U and gamma(10) < 11 * U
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
    out = kt.mul(Bs, a, b)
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
    mag = np.abs(a.coef[:, 1:]).sum(-1) + a.rad
    assert jit._order(float(mag.max()), Bs.k) < Bs.k and float(mag.max()) ** 2 > SERIES_TOL
    da = _hidden(rng, a, 4)
    out = {"sin": lambda: kt.sin_cos(Bs, a, "sin"), "cos": lambda: kt.sin_cos(Bs, a, "cos"),
           "exp": lambda: kt.exp(Bs, a), "recip": lambda: kt.reciprocal(Bs, a)[0]}[op]()
    for z in _points(rng, 3, 6):
        for i in range(4):
            A = _poly_arb(Bs, a.coef[i], z) + arb(float(da[i]))
            exact = {"sin": A.sin, "cos": A.cos, "exp": A.exp, "recip": lambda: 1 / A}[op]()
            assert _within(Bs, out, i, z, exact)


def test_linear_head_program_encloses_arb():
    """The exact-rational linear part applied as one matrix product, plus the nonlinear rest, with input
    remainders; each output's remainder is at least the reference's."""
    x, y, u = symbol("x"), symbol("y"), symbol("u")
    exprs = [parse_arith(t, ["x", "y", "u"]) for t in
             ("x + 0.02*y + 0.1", "y - 0.3*x + 0.06*u + 0.049*sin(x) - x*y/7", "0.5*u")]
    prog = compile_program(exprs, [x, y, u], linear_head=True)
    assert prog.rest[0] == -1 and prog.rest[2] == -1 and prog.rest[1] >= 0
    Bs = basis(3, 4)
    R = reference_basis(3, 4)
    rng = np.random.default_rng(12)
    S = 5
    coef = rng.normal(size=(S, 3, Bs.N)) * 0.2 / (1 + Bs.deg) ** 2
    rad = np.abs(rng.normal(size=(S, 3))) * 1e-3
    out, orad, bad, _, _ = kt.run_program(prog, Bs, coef, rad, 2)
    assert out.shape == (S, 3, Bs.N) and not bad.any()
    for s in range(S):
        _, ref_rad, _ = run_tm_stacked(prog, R, coef[s:s + 1], rad[s:s + 1])
        assert np.all(orad[s] >= ref_rad[0])
    for z in _points(rng, 3, 6):
        for s in range(S):
            d = rad[s] * rng.choice([-1.0, 1.0], 3)
            X, Y, V = (_poly_arb(Bs, coef[s, i], z) + arb(float(d[i])) for i in range(3))
            env = {x: X, y: Y, u: V}
            for i, e in enumerate(exprs):
                assert _within(Bs, TM(out[:, i], orad[:, i]), s, z, arb_eval(e, env)), (i, s)


@pytest.mark.parametrize("n,k", [(2, 4), (4, 4), (3, 5)])
def test_series_powers_enclose_exact_powers(n, k):
    """Every F^j of the series kernel encloses the arb power of F + delta, and bounds the reference's."""
    rng = np.random.default_rng(10 * n + k)
    Bs = basis(n, k)
    R = reference_basis(n, k)
    B = 5
    F = _random_tm(Bs, rng, B, 0.9, 3e-4)
    F.coef[:, 0] = 0.0
    dF = _hidden(rng, F, B)
    for j in range(1, k + 1):
        tj = kt.power(Bs, F, j)
        for i in range(B):
            _, pr, _ = R.power_table(F[i:i + 1], k)
            assert tj.rad[i] >= pr[0, j - 1]
        for z in _points(rng, n, 4):
            for i in range(B):
                A = _poly_arb(Bs, F.coef[i], z) + arb(float(dF[i]))
                assert _within(Bs, tj, i, z, A ** j), (n, k, i, j)


def test_series_cross_terms_are_attained():
    """F linear with positive coefficients and remainder +r at z = 1: (a + r)^j - a^j is attained, so an
    under-estimated cross term of any power fails."""
    Bs = basis(3, 4)
    F = TM(np.zeros((1, Bs.N)), np.array([0.05]))
    F.coef[0, Bs.linear_index] = [0.2, 0.3, 0.1]
    z = np.ones(3)
    A = _poly_arb(Bs, F.coef[0], z) + arb(0.05)
    for j in range(1, 5):
        tj = kt.power(Bs, F, j)
        assert _within(Bs, tj, 0, z, A ** j), j
        d = A ** j - _poly_arb(Bs, tj.coef[0], z)
        assert float(d.mid()) > 0.9 * float(tj.rad[0])  # nearly attained: no slack to hide a missing term
