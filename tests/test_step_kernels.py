"""The step kernels of velm.reach.jit against exact arithmetic: ``observe`` (the box of p + G e, the linear
atoms' bounds, the controller's TM and range) and ``phi_update`` in 200-bit arb at random points, and
``remainder_update`` in exact rationals."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

flint = pytest.importorskip("flint")
from flint import arb, ctx  # noqa: E402
from arb_oracle import poly_arb  # noqa: E402

from velm.reach import jit  # noqa: E402
from velm.reach.engine import queue_upf  # noqa: E402
from velm.reach.tm import basis  # noqa: E402
from velm.rounding import gamma  # noqa: E402

ctx.prec = 200


def _inside(v: arb, lo: float, hi: float) -> bool:
    return not (v < arb(float(lo)) or v > arb(float(hi)))


@pytest.mark.parametrize("n,k,m,used", [(2, 3, 1, 4), (3, 4, 2, 9), (4, 2, 1, 0)])
def test_observe_encloses_arb(n, k, m, used):
    """At random z and e in [-1, 1]: s = p(z) + G e lies in the box; every linear atom a . s + c (inexact
    coefficients: a_m +- a_r) is below its bound; the controller v = K s + b lies in [Vlo, Vhi], and the TM
    (vc, vrad) encloses K p(z) + b."""
    rng = np.random.default_rng(10 * n + k)
    Bs = basis(n, k)
    B, Q, n_lin = 3, 4, 2
    p = rng.normal(size=(B, n, Bs.N)) * 0.4 / (1 + Bs.deg) ** 2
    G = np.zeros((B, n, Q * n))
    G[:, :, :used] = rng.normal(size=(B, n, used)) * 0.01
    g = np.abs(G).sum(-1) * (1 + 1e-12)
    Am = rng.normal(size=(n_lin, n))
    Ar = np.abs(rng.normal(size=(n_lin, n))) * 1e-9
    c_hi = rng.normal(size=n_lin)
    K = rng.normal(size=(B, m, n))
    M = np.ascontiguousarray(np.concatenate([np.broadcast_to(Am, (B, n_lin, n)), K], axis=1))
    bt = rng.normal(size=(B, m)) * 0.1
    low, high = np.full(m, -0.5), np.full(m, 0.5)
    zero = np.zeros((B, n))
    out = jit.observe(p, G, used, g, M, np.abs(M), n_lin, gamma(n + 1), Ar, True, c_hi, bt, True, zero, zero, False,
                      low, high, 1e8, Bs.oddf, Bs.upf, queue_upf(Bs, Q, n), Bs.eta)
    Rlo, Rhi, lo, hi, big, vals, vc, vrad, Vlo, Vhi, bv, Ulo, Uhi, inside, code, all_inside = out
    assert not big.any()
    for z in [np.ones(n), -np.ones(n)] + [rng.uniform(-1, 1, n) for _ in range(4)]:
        for e in [np.ones(Q * n), -np.ones(Q * n), rng.uniform(-1, 1, Q * n)]:
            for b in range(B):
                s = [poly_arb(Bs, p[b, i], z) + sum((arb(float(G[b, i, q])) * arb(float(e[q])) for q in range(used)),
                                                    arb(0)) for i in range(n)]
                for i in range(n):
                    assert _inside(s[i], Rlo[b, i], Rhi[b, i]) and _inside(s[i], lo[b, i], hi[b, i])
                for r in range(n_lin):  # the worst coefficient inside a_m +- a_r: a_m + a_r sign(s)
                    worst = sum((abs(s[j]) * arb(float(Ar[r, j])) + arb(float(Am[r, j])) * s[j] for j in range(n)),
                                arb(0)) + arb(float(c_hi[r]))
                    assert not (worst > arb(float(vals[b, r])))
                for a in range(m):
                    v = sum((arb(float(K[b, a, j])) * s[j] for j in range(n)), arb(0)) + arb(float(bt[b, a]))
                    assert _inside(v, Vlo[b, a], Vhi[b, a])
                    vp = sum((arb(float(K[b, a, j])) * poly_arb(Bs, p[b, j], z) for j in range(n)), arb(0)) \
                        + arb(float(bt[b, a]))
                    d = vp - poly_arb(Bs, vc[b, a], z)
                    assert not (d > arb(float(vrad[b, a])) or d < -arb(float(vrad[b, a])))
    # a linear p: each bound is attained at z = sign(a L), e = sign(a G); nearly attained, so a bound that
    # dropped the symbolic share (sum |a G|) or the polynomial part would fail
    lin = np.zeros_like(p)
    lin[:, :, 0] = p[:, :, 0]
    lin[:, :, Bs.linear_index] = p[:, :, Bs.linear_index]
    out = jit.observe(lin, G, used, g, M, np.abs(M), n_lin, gamma(n + 1), np.zeros((n_lin, n)), False, c_hi, bt, True,
                      zero, zero, False, low, high, 1e8, Bs.oddf, Bs.upf, queue_upf(Bs, Q, n), Bs.eta)
    vals2, Vhi2 = out[5], out[9]
    for b in range(B):
        L = lin[b][:, Bs.linear_index]  # (n, n): s = c + L z + G e
        for r in range(n_lin + m):
            row = M[b, r]
            z = np.sign(row @ L)
            e = np.sign(row @ G[b])
            s_ = [arb(float(lin[b, i, 0])) + sum((arb(float(L[i, j])) * arb(float(z[j])) for j in range(n)), arb(0))
                  + sum((arb(float(G[b, i, q])) * arb(float(e[q])) for q in range(Q * n)), arb(0)) for i in range(n)]
            v = sum((arb(float(row[j])) * s_[j] for j in range(n)), arb(0))
            v_up = v + (arb(float(c_hi[r])) if r < n_lin else arb(float(bt[b, r - n_lin])))
            top = arb(float(vals2[b, r])) if r < n_lin else arb(float(Vhi2[b, r - n_lin]))
            assert not (v_up > top)
            assert float((top - v_up).mid()) <= 1e-9 * (1 + abs(float(v.mid()))), (b, r)
    # the saturation pattern follows the range
    assert np.array_equal(inside, (Vlo >= low) & (Vhi <= high))
    assert np.all(Ulo == np.minimum(np.maximum(Vlo, low), high))


@pytest.mark.parametrize("pattern", ["inside", "mixed"])
def test_phi_update_bounds_every_slope_matrix(pattern):
    """For point matrices Jx, Ju inside the interval Jacobians and every clip slope lambda allowed by the
    saturation pattern (1 inside, 0 saturated, [0, 1] partly), A = Jx + Ju diag(lambda) K satisfies
    |A - Phi| + gamma_{n+1} |Phi| <= JrP (arb)."""
    rng = np.random.default_rng(7)
    n, m, B = 3, 2, 2
    Jm = rng.normal(size=(B, n, n + m))
    Jr = np.abs(rng.normal(size=(B, n, n + m))) * 0.05
    Jlo, Jhi = Jm - Jr, Jm + Jr
    K = rng.normal(size=(B, m, n))
    code = np.ones((B, m), dtype=np.int8) if pattern == "inside" else np.array([[0, 2], [1, 0]], dtype=np.int8)
    gn, gm = gamma(n + 1), gamma(m + 1)
    Bs = basis(n, 2)
    Phi, JrP, bad = jit.phi_update(Jlo, Jhi, K, code, pattern == "inside", n, gm, gn, Bs.upf, Bs.eta)
    assert not bad.any()
    for _ in range(20):
        for b in range(B):
            f = rng.uniform(0, 1, size=(n, n + m))
            f[:, :][rng.uniform(size=(n, n + m)) < 0.3] = rng.choice([0.0, 1.0])
            J = [[arb(float(Jlo[b, i, c])) + (arb(float(Jhi[b, i, c])) - arb(float(Jlo[b, i, c]))) * arb(float(f[i, c]))
                  for c in range(n + m)] for i in range(n)]
            lam = [arb(1) if code[b, a] == 1 else arb(0) if code[b, a] == 2
                   else arb(float(rng.choice([0, 1, rng.uniform()]))) for a in range(m)]
            for i in range(n):
                for j in range(n):
                    A = J[i][j] + sum((J[i][n + a] * lam[a] * arb(float(K[b, a, j])) for a in range(m)), arb(0))
                    lhs = abs(A - arb(float(Phi[b, i, j]))) + arb(gn) * abs(arb(float(Phi[b, i, j])))
                    assert not (lhs > arb(float(JrP[b, i, j]))), (b, i, j)


def test_remainder_update_in_exact_rationals():
    """G_{t+1} = [Phi G, diag(r)]: the copied columns are fl(Phi G), r >= qr + JrP g + eps (+ the boxed oldest
    block once the queue is full), and the new g >= sum |G_{t+1}| per row, all in exact rationals."""
    rng = np.random.default_rng(3)
    n, Q, B = 3, 4, 2
    Bs = basis(n, 2)
    for t in (2, Q - 1, Q + 1):
        used_prev = min(t, Q) * n
        G = np.zeros((B, n, Q * n))
        G[:, :, :used_prev] = rng.normal(size=(B, n, used_prev)) * 0.1
        g = np.abs(G).sum(-1) * (1 + 1e-12)
        Phi = rng.normal(size=(B, n, n))
        JrP = np.abs(rng.normal(size=(B, n, n))) * 1e-3
        qr = np.abs(rng.normal(size=(B, n))) * 1e-4
        eps = np.abs(rng.normal(size=n)) * 1e-3
        Gn = np.zeros_like(G)
        zero = np.zeros((B, n))
        gnew, _ = jit.remainder_update(Phi, JrP, G, Gn, t, Q, qr, g, eps, zero, zero, np.zeros(n), np.zeros(n), False,
                                       Bs.upf, queue_upf(Bs, Q, n), Bs.eta)
        w = t % Q
        used = min(t + 1, Q) * n
        for b in range(B):
            PG = Phi[b] @ G[b]
            for i in range(n):
                for q in range(Q * n):
                    if w * n <= q < (w + 1) * n or q >= used_prev:
                        continue
                    # a computed product: within gamma_{n+1} |Phi| |G| of the exact one (JrP covers that)
                    exact = sum(Fraction(float(Phi[b, i, j])) * Fraction(float(G[b, j, q])) for j in range(n))
                    err = abs(Fraction(float(Gn[b, i, q])) - exact)
                    assert err <= Fraction(gamma(n + 1)) * sum(abs(Fraction(float(Phi[b, i, j]))) * abs(
                        Fraction(float(G[b, j, q]))) for j in range(n))
                    assert np.isclose(Gn[b, i, q], PG[i, q], rtol=1e-12, atol=1e-300)
                r = Fraction(float(qr[b, i])) + Fraction(float(eps[i])) + sum(
                    Fraction(float(JrP[b, i, j])) * Fraction(float(g[b, j])) for j in range(n))
                if t >= Q:  # the oldest block, moved through Phi, is boxed into r (at least its exact size
                    # less the product's rounding, which JrP covers)
                    for q in range(w * n, (w + 1) * n):
                        terms = [Fraction(float(Phi[b, i, j])) * Fraction(float(G[b, j, q])) for j in range(n)]
                        r += max(Fraction(0), abs(sum(terms)) - Fraction(gamma(n + 1)) * sum(abs(x) for x in terms))
                assert Fraction(float(Gn[b, i, w * n + i])) >= r
                assert all(Gn[b, i, w * n + j] == 0.0 for j in range(n) if j != i)
                assert Fraction(float(gnew[b, i])) >= sum(abs(Fraction(float(v))) for v in Gn[b, i, :used])
