"""The compiled kernels (numba) of the reachability engine: the one implementation of every bound.

Each kernel computes its coefficients in round-to-nearest and adds every error term of docs/soundness.md
§4-§7 with the constants of :mod:`velm.rounding`, for each batch element on its own:

* :func:`run_program` runs a compiled TM program (all ops: sums, products, powers, scaled terms, sin/cos
  paired, exp, 1/x; the exact-rational linear head and the coefficient cutoff) on a batch;
* :func:`observe` computes the box of the step set p + G e, the bounds of the linear atoms and the
  controller's Taylor model with its saturation pattern;
* :func:`saturate` encloses clip(v, low, high) of Taylor models (the controller's saturation, the state clip);
* :func:`tm_range` encloses the range of Taylor models;
* :func:`phi_update` forms the slope matrices Phi and their radius;
* :func:`remainder_update` advances the symbolic remainder queue;
* :func:`run_interval_program` runs a compiled program on intervals (the interval Jacobian).

Every choice a kernel makes (the expansion order of an intrinsic, the refined Lagrange bound of wide sin/cos
arguments, whether a cutoff swept something) is made per element from that element's numbers only. The
transcendental functions are the C library's (glibc: < 1 ulp), inside the margin of assumption 2
(:data:`velm.rounding.LIBM_ULPS`). numba compiles without ``fastmath``: IEEE-754 round-to-nearest, no
reassociation; a fused multiply-add LLVM may form rounds once instead of twice, which every a-priori bound
used here also covers. The kernels are tested against arb (tests/test_tm.py, tests/test_reach_jit.py) and,
one-sidedly, against the numpy reference of the same bounds (tests/reference_tm.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from velm.reach.program import Program, head_tables
from velm.reach.tm import SERIES_TOL
from velm.rounding import GAMMA_SLACK, LIBM_REL, PHASE_SLACK, POW_REL, TINY, TRIG_MAX, U, ops_factor

__all__ = ["encode_program", "run_program", "observe", "saturate", "tm_range", "phi_update", "remainder_update",
           "run_interval_program"]

_REL, _TINY, _TRIG_MAX = LIBM_REL, TINY, TRIG_MAX
_LAGRANGE_F = ops_factor(4)  # dmag * fmag^(k+1) / (k+1)! and the product with it
_RECIP_LAG_F = ops_factor(2)  # fmag^(k+1) * dmag^(k+2)

# op codes of the encoded program
IN, CONST, ADD, ADDC, MUL, SCALE, POW, RECIP, SIN, COS, EXP = range(11)
_CODES = {"in": IN, "const": CONST, "add": ADD, "addc": ADDC, "mul": MUL, "scale": SCALE, "pow": POW,
          "recip": RECIP, "sin": SIN, "cos": COS, "exp": EXP}
_TWO_OVER_PI = 2.0 / math.pi


# ------------------------------------------------------------------------------------------- encoding
def encode_program(prog: Program) -> tuple:
    """Flat arrays of a program (cached on it): for a ``linear_head`` program the arguments of
    :func:`run_program`, else those of :func:`run_interval_program`. Multi-argument sums and products become chains
    of two-argument ops, left to right; sin and cos of the same argument are paired (``partner``) so that they
    share the powers of the argument."""
    if prog.encoded is not None:
        return prog.encoded
    codes, a0, a1, ns, mids, rads, ivlo, ivhi = [], [], [], [], [], [], [], []
    where: list[int] = []  # original op index -> register

    def emit(code, x=0, y=0, n=0, mid=0.0, rad=0.0, iv=None) -> int:
        ivlo.append(float(iv.lo) if iv is not None else 0.0)
        ivhi.append(float(iv.hi) if iv is not None else 0.0)
        codes.append(code)
        a0.append(x)
        a1.append(y)
        ns.append(n)
        mids.append(mid)
        rads.append(rad)
        return len(codes) - 1

    for op in prog.ops:
        c = _CODES[op.code]
        if c in (ADD, MUL):
            r = where[op.args[0]]
            for a in op.args[1:]:
                r = emit(c, r, where[a])
        elif c == IN:
            r = emit(IN, n=op.n)
        elif c == CONST:
            r = emit(CONST, mid=op.mid, rad=op.rad, iv=op.iv)
        elif c in (ADDC, SCALE):
            r = emit(c, where[op.args[0]], mid=op.mid, rad=op.rad, iv=op.iv)
        elif c == POW:
            r = emit(POW, where[op.args[0]], n=op.n)
        else:  # recip, sin, cos, exp
            r = emit(c, where[op.args[0]])
        where.append(r)
    partner = np.full(len(codes), -1, dtype=np.int64)
    first: dict[int, int] = {}
    for i, c in enumerate(codes):
        if c in (SIN, COS):
            j = first.get(a0[i])
            if j is None:
                first[a0[i]] = i
            elif partner[j] == -1 and codes[j] != c:
                partner[j] = i
                partner[i] = -2  # computed together with op j
    base = (np.array(codes, dtype=np.int64), np.array(a0, dtype=np.int64), np.array(a1, dtype=np.int64),
            np.array(ns, dtype=np.int64))
    if prog.rest is None:  # a plain program (run on intervals): ops, constants' endpoints, outputs
        enc = base + (np.array(ivlo, dtype=float), np.array(ivhi, dtype=float),
                      np.array([where[o] for o in prog.outputs], dtype=np.int64))
        prog.encoded = enc
        return enc
    rest = np.array([where[r] if r >= 0 else -1 for r in prog.rest], dtype=np.int64)
    tab = head_tables(prog)
    enc = base + (np.array(mids, dtype=float), np.array(rads, dtype=float), partner,
           np.ascontiguousarray(prog.lin_mid, dtype=float), np.ascontiguousarray(tab["A_sum"], dtype=float),
           np.ascontiguousarray(tab["A_rad"], dtype=float), np.ascontiguousarray(prog.const_mid, dtype=float),
           np.ascontiguousarray(prog.const_rad, dtype=float), rest)
    prog.encoded = enc
    return enc


# ------------------------------------------------------------------------------------------- scalar helpers
@njit(cache=True, inline="always")
def _up(x, upf, eta):
    return x * upf + eta


@njit(cache=True)
def _bounds3(c, oddf):
    """(down, up, sum |c|) in round-to-nearest (not yet made upper bounds) with p(z) in [c0 - down, c0 + up]:
    monomials with only even exponents lie in [0, 1], the others in [-1, 1] (soundness.md §4)."""
    d = 0.0
    u = 0.0
    s = 0.0
    for i in range(c.shape[0]):
        v = c[i]
        nc = 0.0 if i == 0 else 1.0
        if v >= 0.0:
            d += v * oddf[i]
            u += v * nc
            s += v
        else:
            w = -v  # also NaN
            d += w * nc
            u += w * oddf[i]
            s += w
    return d, u, s


@njit(cache=True)
def _widen_lo(v):
    return np.nextafter(v - abs(v) * _REL - _TINY, -np.inf)


@njit(cache=True)
def _widen_hi(v):
    return np.nextafter(v + abs(v) * _REL + _TINY, np.inf)


@njit(cache=True)
def _has_point(lo, hi, phase):
    """Conservatively: does [lo, hi] contain (phase + 4k) pi/2 for an integer k (True when unsure)."""
    tlo = lo * _TWO_OVER_PI
    thi = hi * _TWO_OVER_PI
    klo = math.ceil((tlo - (abs(tlo) * PHASE_SLACK + PHASE_SLACK) - phase) / 4.0) if tlo == tlo else -1e300
    khi = math.floor((thi + (abs(thi) * PHASE_SLACK + PHASE_SLACK) - phase) / 4.0) if thi == thi else 1e300
    return not (klo > khi)


@njit(cache=True)
def _trig_mag(lo, hi, is_sin):
    """Upper bound of max |sin| (or |cos|) over [lo, hi] (the magnitude of ``Interval.sin``/``cos``)."""
    if lo == hi and abs(lo) <= _TRIG_MAX:
        v = math.sin(lo) if is_sin else math.cos(lo)
        return max(abs(max(_widen_lo(v), -1.0)), abs(min(_widen_hi(v), 1.0)))
    if not (abs(lo) <= _TRIG_MAX and abs(hi) <= _TRIG_MAX) or hi - lo >= 6.0:
        return 1.0
    if _has_point(lo, hi, 1 if is_sin else 0) or _has_point(lo, hi, 3 if is_sin else 2):
        return 1.0  # an extremum +-1 inside
    flo = math.sin(lo) if is_sin else math.cos(lo)
    fhi = math.sin(hi) if is_sin else math.cos(hi)
    a = max(_widen_lo(min(flo, fhi)), -1.0)
    b = min(_widen_hi(max(flo, fhi)), 1.0)
    return max(abs(a), abs(b))


@njit(cache=True)
def _pow_up(x, n):
    """Upper bound of x**n for x >= 0 (as ``tm._pow_up``: a power within 16 ulps, widened)."""
    return x ** n * POW_REL + TINY


@njit(cache=True)
def _order(q, k):
    """The expansion order j <= k at which the next term ~ q^(j+1) drops below SERIES_TOL (any order is sound:
    its own Lagrange remainder is added; this only saves products)."""
    if not (q < 1.0):
        return k
    if q == 0.0:
        return 1
    j = math.ceil(math.log(SERIES_TOL) / math.log(q)) - 1
    return min(max(j, 1), k)


# ------------------------------------------------------------------------------------------- TM operations
@njit(cache=True)
def _mul_coef(a, b, out, pi, pj, tt):
    for t in range(out.shape[0]):
        out[t] = 0.0
    for q in range(pi.shape[0]):
        out[tt[q]] += a[pi[q]] * b[pj[q]]


@njit(cache=True)
def _mul(a, ar, b, br, out, deg, pi, pj, tt, K, g_mul, upf, eta):
    """out = coefficients of a * b; returns the remainder radius: the dropped pairs sum_{d1+d2>k} A_d1 B_d2
    (degree masses), the rounding g_mul sa sb and the cross terms sa rb + ra (sb + rb). out must not alias a, b."""
    _mul_coef(a, b, out, pi, pj, tt)
    A = np.zeros(K + 1)
    Bm = np.zeros(K + 1)
    sa = 0.0
    sb = 0.0
    for i in range(a.shape[0]):
        x = abs(a[i])
        y = abs(b[i])
        A[deg[i]] += x
        Bm[deg[i]] += y
        sa += x
        sb += y
    trunc = 0.0
    for d1 in range(K + 1):
        for d2 in range(K + 1 - d1, K + 1):
            trunc += A[d1] * Bm[d2]
    rest = sa * (g_mul * sb + br) + ar * (sb + br)
    return _up(trunc + rest, upf, eta)


@njit(cache=True)
def _series(F, Frad, mid, rad, lag, kk, out, deg, pi, pj, tt, K, g_mul, upf, eta):
    """out = sum_{j=1..kk} (mid_j +- rad_j) F^j + (mid_0 +- rad_0) + [-lag, lag]; returns the remainder.

    The powers F^j = F^(j-1) F are products as in :func:`_mul` with the F side prepared once: the weights
    Vb_i = (mass of F's degrees that drop with monomial i) + g_mul sb + rb give the dropped pairs, the rounding
    and the cross term sa rb of each product in one sum, and r_j = |F^(j-1)| . Vb + r_(j-1) (sb + rb). The
    series dot product adds gamma_(kk+1) sum |mid_j| S_j. F has no constant term."""
    N = F.shape[0]
    P = np.empty((kk, N))
    P[0, :] = F
    FD = np.zeros(K + 1)
    sb = 0.0
    for i in range(N):
        x = abs(F[i])
        FD[deg[i]] += x
        sb += x
    rb = Frad
    # Vb_i = sum_{d: deg i + d > K} FD_d + g_mul sb + rb
    Wd = np.zeros(K + 1)
    for e in range(K + 1):
        w = 0.0
        for d in range(K + 1 - e, K + 1):
            w += FD[d]
        Wd[e] = w
    tail = g_mul * sb + rb
    for j in range(1, kk):
        _mul_coef(P[j - 1], F, P[j], pi, pj, tt)
    S = np.empty(kk)
    T = np.empty(kk)
    for j in range(kk):
        s = 0.0
        tv = 0.0
        for i in range(N):
            x = abs(P[j, i])
            s += x
            tv += x * (Wd[deg[i]] + tail)
        S[j] = s
        T[j] = tv
    pr = np.empty(kk)
    pr[0] = Frad
    sbrb = sb + rb
    for j in range(1, kk):
        pr[j] = T[j - 1] + pr[j - 1] * sbrb
    for j in range(1, kk):
        pr[j] = _up(pr[j], upf, eta)
    for i in range(N):
        out[i] = 0.0
    for j in range(kk):
        mj = mid[j + 1]
        for i in range(N):
            out[i] += mj * P[j, i]
    out[0] = mid[0]
    gk = gamma_jit(kk + 1)
    tot = 0.0
    for j in range(kk):
        tot += abs(mid[j + 1]) * (pr[j] + gk * S[j]) + rad[j + 1] * (S[j] + pr[j])
    tot += rad[0]
    return _up(tot + lag, upf, eta)


@njit(cache=True)
def gamma_jit(m):
    g = m * U / (1.0 - m * U)
    return g * (1.0 + GAMMA_SLACK)


@njit(cache=True)
def _lagrange(dmag, fmag, kk, fact):
    r = dmag * _pow_up(fmag, kk + 1) / fact[kk + 1]
    r = r * _LAGRANGE_F + _TINY
    return np.inf if r != r else r


@njit(cache=True)
def _range_of(c, rad, oddf, upf, eta):
    d, u, _ = _bounds3(c, oddf)
    lo = np.nextafter(c[0] - _up(d + rad, upf, eta), -np.inf)
    hi = np.nextafter(c[0] + _up(u + rad, upf, eta), np.inf)
    return lo, hi


@njit(cache=True)
def _sin_cos(a, ar, out_s, out_c, want_s, want_c, deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta):
    """sin and/or cos of the TM (a, ar) by Taylor expansion at its constant term c0; returns the two
    remainder radii. Coefficients sin^(j)(c0)/j! enclosed per assumption 2, the Lagrange remainder with
    |sin^(kk+1)| <= 1 (or, for arguments of magnitude >= 0.25, the interval bound over the TM's range)."""
    c0 = a[0]
    F = a.copy()
    F[0] = 0.0
    d, u, _ = _bounds3(F, oddf)
    fmag = _up(max(_up(d, upf, eta), _up(u, upf, eta)) + ar, upf, eta)
    if abs(c0) <= _TRIG_MAX:
        s = math.sin(c0)
        c = math.cos(c0)
        es = abs(s) * _REL + _TINY
        ec = abs(c) * _REL + _TINY
    else:  # also NaN: do not trust the argument reduction, use [-1, 1]
        s = 0.0
        c = 0.0
        es = 1.0
        ec = 1.0
    kk = _order(fmag, K)
    cyc = np.array([s, c, -s, -c])
    ecyc = np.array([es, ec])
    small = fmag < 0.25
    if not small:
        lo = np.nextafter(c0 - _up(_up(d, upf, eta) + ar, upf, eta), -np.inf)
        hi = np.nextafter(c0 + _up(_up(u, upf, eta) + ar, upf, eta), np.inf)
    mid = np.empty(kk + 1)
    rad = np.empty(kk + 1)
    rs = 0.0
    rc = 0.0
    for which in range(2):
        if (which == 0 and not want_s) or (which == 1 and not want_c):
            continue
        for j in range(kk + 1):
            m = cyc[(j + which) % 4] / fact[j]
            mid[j] = m
            rad[j] = np.nextafter(np.nextafter(ecyc[(j + which) % 2] / fact[j], np.inf) + 2.0 * U * abs(m), np.inf)
        if small:
            dk1 = 1.0
        else:
            jj = (kk + 1 + which) % 4  # cos^(j) = sin^(j+1)
            dk1 = _trig_mag(lo, hi, jj % 2 == 0)
        lag = _lagrange(dk1, fmag, kk, fact)
        out = out_s if which == 0 else out_c  # one call site: a smaller function to compile
        r = _series(F, ar, mid, rad, lag, kk, out, deg, pi, pj, tt, K, g_mul, upf, eta)
        if which == 0:
            rs = r
        else:
            rc = r
    return rs, rc


@njit(cache=True)
def _exp(a, ar, out, deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta):
    c0 = a[0]
    F = a.copy()
    F[0] = 0.0
    d, u, _ = _bounds3(F, oddf)
    fmag = _up(max(_up(d, upf, eta), _up(u, upf, eta)) + ar, upf, eta)
    kk = _order(fmag, K)
    e = np.exp(c0)
    ee = abs(e) * _REL + _TINY
    mid = np.empty(kk + 1)
    rad = np.empty(kk + 1)
    for j in range(kk + 1):
        m = e / fact[j]
        mid[j] = m
        rad[j] = np.nextafter(np.nextafter(ee / fact[j], np.inf) + 2.0 * U * abs(m), np.inf)
    hi = np.nextafter(c0 + _up(_up(u, upf, eta) + ar, upf, eta), np.inf)
    eh = np.exp(hi)
    dk1 = _widen_hi(eh)
    lag = _lagrange(dk1, fmag, kk, fact)
    return _series(F, ar, mid, rad, lag, kk, out, deg, pi, pj, tt, K, g_mul, upf, eta)


@njit(cache=True)
def _reciprocal(a, ar, out, deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta):
    """1/t by expansion at c0 (coefficients (-1)^j c0^-(j+1) from repeated products of fl(1/c0), relative error
    2 gamma_(2j+4); Lagrange remainder S^(kk+1) / mig^(kk+2)); returns (radius, bad) with bad where the
    range may contain 0 (the output is then meaningless)."""
    N = a.shape[0]
    lo, hi = _range_of(a, ar, oddf, upf, eta)
    bad = (lo <= 0.0 and hi >= 0.0) or not (abs(lo) < np.inf and abs(hi) < np.inf)
    F = a.copy()
    F[0] = 0.0
    Frad = ar
    c0 = a[0]
    mig = min(abs(lo), abs(hi))
    if bad:
        c0 = 1.0
        for i in range(N):
            F[i] = 0.0
        Frad = 0.0
        mig = 1.0
    d, u, _ = _bounds3(F, oddf)
    fmag = _up(max(_up(d, upf, eta), _up(u, upf, eta)) + Frad, upf, eta)
    dmag = np.nextafter(1.0 / mig, np.inf)
    kk = _order(fmag * dmag, K)
    inv = 1.0 / c0
    mid = np.empty(kk + 1)
    rad = np.empty(kk + 1)
    mg = 1.0
    for j in range(kk + 1):
        mg = mg * inv  # (1/c0)^(j+1) by repeated products: relative error <= (1+u)^(2j+2) - 1
        mid[j] = mg if j % 2 == 0 else -mg
        rad[j] = abs(mg) * (2.0 * gamma_jit(2 * j + 4)) + _TINY
    lag = _pow_up(fmag, kk + 1) * _pow_up(dmag, kk + 2)
    lag = lag * _RECIP_LAG_F + _TINY
    if lag != lag:
        lag = np.inf
    r = _series(F, Frad, mid, rad, lag, kk, out, deg, pi, pj, tt, K, g_mul, upf, eta)
    return r, bad


# ------------------------------------------------------------------------------------------- the program
@njit(cache=True)
def run_program(codes, a0, a1, ns, mids, rads, partner, lin_mid, A_sum, A_rad, const_mid, const_rad, rest,
                pc, pr, uc, ur, deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta, cutoff, rescale):
    """Run an encoded ``linear_head`` program on the state TMs (pc, pr) and action TMs (uc, ur) of a batch
    (S, n, N) / (S, m, N), then sweep coefficients below ``cutoff`` (relative to each output's magnitude
    with ``rescale``) into the remainders. Returns coef (S, n_out, N), rad (S, n_out), bad (S,)
    and the range [lo, hi] (S, n_out) of each output's polynomial (without its remainder)."""
    S, n, N = pc.shape
    R = codes.shape[0]
    n_out = lin_mid.shape[0]
    n_in = lin_mid.shape[1]
    regc = np.zeros((R, N))
    regr = np.zeros(R)
    out = np.empty((S, n_out, N))
    orad = np.empty((S, n_out))
    olo = np.empty((S, n_out))
    ohi = np.empty((S, n_out))
    bad = np.zeros(S, dtype=np.bool_)
    tmp1 = np.empty(N)
    tmp2 = np.empty(N)
    absin = np.empty(n_in)
    rin = np.empty(n_in)
    for s in range(S):
        for i in range(R):
            c = codes[i]
            x = a0[i]
            if c == IN:
                j = ns[i]
                if j < n:
                    regc[i, :] = pc[s, j]
                    regr[i] = pr[s, j]
                else:
                    regc[i, :] = uc[s, j - n]
                    regr[i] = ur[s, j - n]
            elif c == CONST:
                regc[i, :] = 0.0
                regc[i, 0] = mids[i]
                regr[i] = rads[i]
            elif c == ADD:
                y = a1[i]
                tot = 0.0
                for q in range(N):
                    v = regc[x, q] + regc[y, q]
                    regc[i, q] = v
                    tot += abs(v)
                regr[i] = _up(regr[x] + regr[y] + U * tot, upf, eta)
            elif c == ADDC:
                regc[i, :] = regc[x]
                regc[i, 0] = regc[x, 0] + mids[i]
                regr[i] = _up(regr[x] + rads[i] + U * abs(regc[i, 0]), upf, eta)
            elif c == SCALE:
                mid = mids[i]
                sa = 0.0
                for q in range(N):
                    regc[i, q] = regc[x, q] * mid
                    sa += abs(regc[x, q])
                am = abs(mid)
                regr[i] = _up(am * regr[x] + rads[i] * (sa + regr[x]) + U * am * sa, upf, eta)
            elif c == MUL:
                y = a1[i]
                regr[i] = _mul(regc[x], regr[x], regc[y], regr[y], regc[i], deg, pi, pj, tt, K, g_mul, upf, eta)
            elif c == POW:
                # square and multiply
                e = ns[i]
                have = False
                base = regc[x].copy()
                br = regr[x]
                res = np.empty(N)
                rr = 0.0
                while e:
                    if e & 1:
                        if not have:
                            res[:] = base
                            rr = br
                            have = True
                        else:
                            rr = _mul(res, rr, base, br, tmp1, deg, pi, pj, tt, K, g_mul, upf, eta)
                            res[:] = tmp1
                    e >>= 1
                    if e:
                        br = _mul(base, br, base, br, tmp2, deg, pi, pj, tt, K, g_mul, upf, eta)
                        base[:] = tmp2
                regc[i, :] = res
                regr[i] = rr
            elif c == RECIP:
                r, b = _reciprocal(regc[x], regr[x], regc[i], deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta)
                regr[i] = r
                if b:
                    bad[s] = True
            elif c == SIN or c == COS:
                p = partner[i]
                if p == -2:
                    continue  # computed with its partner
                si = i if c == SIN else p  # -1: not wanted
                ci = i if c == COS else p
                rs, rc = _sin_cos(regc[x], regr[x], regc[si] if si >= 0 else tmp1, regc[ci] if ci >= 0 else tmp1,
                                  si >= 0, ci >= 0, deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta)
                if si >= 0:
                    regr[si] = rs
                if ci >= 0:
                    regr[ci] = rc
            elif c == EXP:
                regr[i] = _exp(regc[x], regr[x], regc[i], deg, pi, pj, tt, oddf, fact, K, g_mul, upf, eta)
        # ---- the linear head: out_i = L_i . inputs + const_i + rest_i
        for j in range(n_in):
            row = pc[s, j] if j < n else uc[s, j - n]
            t = 0.0
            for q in range(N):
                t += abs(row[q])
            absin[j] = t
            rin[j] = pr[s, j] if j < n else ur[s, j - n]
        for i in range(n_out):
            o = out[s, i]
            for q in range(N):
                o[q] = 0.0
            for j in range(n_in):
                L = lin_mid[i, j]
                if L != 0.0:
                    row = pc[s, j] if j < n else uc[s, j - n]
                    for q in range(N):
                        o[q] += L * row[q]
            err = 0.0
            for j in range(n_in):
                err += absin[j] * A_sum[j, i] + rin[j] * A_rad[j, i]
            o[0] += const_mid[i]
            err += const_rad[i] + U * abs(o[0])
            r = rest[i]
            if r >= 0:
                tot = 0.0
                for q in range(N):
                    o[q] += regc[r, q]
                    tot += abs(o[q])
                err += regr[r]
                err += U * tot
            rad_i = _up(err, upf, eta)
            # ---- cutoff
            if cutoff > 0.0:
                thr = cutoff
                if rescale:
                    d, u, _ = _bounds3(o, oddf)
                    thr = cutoff * max(_up(d, upf, eta), _up(u, upf, eta))
                swept = 0.0
                hit = False
                for q in range(1, N):
                    v = abs(o[q])
                    if v < thr:
                        swept += v
                        o[q] = 0.0
                        hit = True
                if hit:
                    rad_i = _up(rad_i + swept, upf, eta)
            orad[s, i] = rad_i
            olo[s, i], ohi[s, i] = _range_of(o, 0.0, oddf, upf, eta)
    return out, orad, bad, olo, ohi


# ------------------------------------------------------------------------------------------- engine steps
@njit(cache=True)
def observe(p, G, used, g, M, aM, n_lin, gn, Ar, ar_any, c_hi, bt, has_ctl, box_lo, box_hi, use_box,
            low, high, divergence, oddf, upf, upf_q, eta):
    """The box of the set p + G e (``used`` columns of G, g >= sum |G| per row), the linear atoms' bounds and
    the controller's TM and its saturation pattern (soundness.md §6, §7). M (B, n_lin + m, n) stacks the
    atoms' coefficients (midpoints, radii Ar, constants' upper bounds c_hi) over the gains of the step; one
    product M p gives both, one M G the atoms' and the controller's share of the symbolic part (bounded
    through the zonotope, sum |M G|). ``upf_q`` is the rounding factor of the sums over the ``used`` columns.

    Returns Rlo, Rhi (the box from the set), lo, hi (``box`` where given), big (B,) (NaN, inf or beyond
    ``divergence``), vals (B, n_lin), vc (B, m, N), vrad, Vlo, Vhi (B, m), bv (B, m, 3), the clipped range Ulo,
    Uhi, inside, code (1 inside, 2 saturated, 0 partly) and all_inside."""
    Bn, n, N = p.shape
    nr = M.shape[1]
    m = nr - n_lin
    Rlo = np.empty((Bn, n))
    Rhi = np.empty((Bn, n))
    big = np.zeros(Bn, dtype=np.bool_)
    Ulo = np.empty((Bn, m))
    Uhi = np.empty((Bn, m))
    inside = np.ones((Bn, m), dtype=np.bool_)
    code = np.ones((Bn, m), dtype=np.int8)
    all_inside = True
    lo = np.empty((Bn, n))
    hi = np.empty((Bn, n))
    vals = np.empty((Bn, n_lin))
    vc = np.empty((Bn, m, N))
    vrad = np.empty((Bn, m))
    Vlo = np.empty((Bn, m))
    Vhi = np.empty((Bn, m))
    bv = np.empty((Bn, m, 3))
    Z = np.empty((nr, N))
    sp = np.empty(n)
    MGrow = np.empty(used)
    for b in range(Bn):
        for j in range(n):
            d, u, s = _bounds3(p[b, j], oddf)
            sp[j] = _up(s, upf, eta)
            c0 = p[b, j, 0]
            plo = np.nextafter(c0 - _up(_up(d, upf, eta), upf, eta), -np.inf)  # range of p
            phi = np.nextafter(c0 + _up(_up(u, upf, eta), upf, eta), np.inf)
            Rlo[b, j] = np.nextafter(plo - g[b, j], -np.inf)
            Rhi[b, j] = np.nextafter(phi + g[b, j], np.inf)
            if use_box:
                lo[b, j] = box_lo[b, j]
                hi[b, j] = box_hi[b, j]
            else:
                lo[b, j] = Rlo[b, j]
                hi[b, j] = Rhi[b, j]
            if not (max(-lo[b, j], hi[b, j]) <= divergence):
                big[b] = True
        for r in range(nr):
            for q in range(N):
                Z[r, q] = 0.0
            for j in range(n):
                w = M[b, r, j]
                if w != 0.0:
                    for q in range(N):
                        Z[r, q] += w * p[b, j, q]
            d, u, sz = _bounds3(Z[r], oddf)
            bz_up = _up(u, upf, eta)
            bz_dn = _up(d, upf, eta)
            # rounding of M p and M G (dot products of n terms): gn |M| (sum |p|, g)
            e0 = 0.0
            e1 = 0.0
            for j in range(n):
                e0 += aM[b, r, j] * sp[j]
                e1 += aM[b, r, j] * g[b, j]
            e0 *= gn
            e1 *= gn
            mg = 0.0
            if used:
                for q in range(used):
                    MGrow[q] = 0.0
                for j in range(n):
                    w = M[b, r, j]
                    if w != 0.0:
                        for q in range(used):
                            MGrow[q] += w * G[b, j, q]
                for q in range(used):
                    mg += abs(MGrow[q])
            if r < n_lin:
                tot = bz_up + e0 + e1 + mg
                if ar_any:
                    for j in range(n):
                        tot += max(abs(lo[b, j]), abs(hi[b, j])) * Ar[r, j]
                vals[b, r] = np.nextafter(np.nextafter(Z[r, 0] + _up(tot, upf_q, eta), np.inf) + c_hi[r], np.inf)
            elif has_ctl:
                i = r - n_lin
                vc[b, i, :] = Z[r]
                c0 = Z[r, 0] + bt[b, i]
                vc[b, i, 0] = c0
                vr = _up(e0 + U * abs(c0), upf, eta)
                vrad[b, i] = vr
                bv[b, i, 0] = bz_dn
                bv[b, i, 1] = bz_up
                bv[b, i, 2] = _up(sz, upf, eta)
                rr = vr + e1 + mg
                vl = np.nextafter(c0 - _up(bz_dn + rr, upf_q, eta), -np.inf)
                vh = np.nextafter(c0 + _up(bz_up + rr, upf_q, eta), np.inf)
                Vlo[b, i] = vl
                Vhi[b, i] = vh
                Ulo[b, i] = min(max(vl, low[i]), high[i])
                Uhi[b, i] = min(max(vh, low[i]), high[i])
                ins = vl >= low[i] and vh <= high[i]
                inside[b, i] = ins
                if not ins:
                    all_inside = False
                    code[b, i] = 2 if (vh <= low[i] or vl >= high[i]) else 0
    return Rlo, Rhi, lo, hi, big, vals, vc, vrad, Vlo, Vhi, bv, Ulo, Uhi, inside, code, all_inside


@njit(cache=True)
def phi_update(Jlo, Jhi, Kt, code, all_inside, n, gm, gn, upf, eta):
    """The point matrices Phi = mid(Jx) + mid(Ju) Lambda K and JrP >= rad(A) + gn |Phi| of the step
    (soundness.md §6; Lambda is 1 where the saturation is inactive, 0 where saturated, [0, 1] else; the
    interval product Ju (Lambda K) in midpoint-radius form with its rounding gm |Ju_m| |LK_m|).
    Returns Phi (B, n, n), JrP (B, n, n) and phi_bad (B,) where either is not finite."""
    Bn = Jlo.shape[0]
    m = Jlo.shape[2] - n
    Phi = np.empty((Bn, n, n))
    JrP = np.empty((Bn, n, n))
    bad = np.zeros(Bn, dtype=np.bool_)
    Jm = np.empty(n + m)
    Jr = np.empty(n + m)
    for b in range(Bn):
        tot = 0.0
        for i in range(n):
            for c in range(n + m):
                mm = Jlo[b, i, c] * 0.5 + Jhi[b, i, c] * 0.5
                Jm[c] = mm
                Jr[c] = np.nextafter(max(Jhi[b, i, c] - mm, mm - Jlo[b, i, c]), np.inf)
            for j in range(n):
                if m:
                    cm = 0.0
                    cr = 0.0
                    ca = 0.0
                    for a in range(m):
                        k = Kt[b, a, j]
                        if all_inside or code[b, a] == 1:
                            lm, lr = k, 0.0
                        elif code[b, a] == 2:
                            lm, lr = 0.0, 0.0
                        else:
                            lm, lr = 0.5 * k, 0.5 * abs(k)  # exact
                        jm = Jm[n + a]
                        jr = Jr[n + a]
                        cm += jm * lm
                        cr += abs(jm) * lr + jr * abs(lm) + jr * lr
                        ca += abs(jm) * abs(lm)
                    ph = Jm[j] + cm
                    jr_ = _up(Jr[j] + (cr + gm * ca) + U * abs(ph), upf, eta)
                else:
                    ph = Jm[j]
                    jr_ = Jr[j]
                Phi[b, i, j] = ph
                v = _up(jr_ + gn * abs(ph), upf, eta)
                JrP[b, i, j] = v
                tot += ph + v
        if not (abs(tot) < np.inf):
            bad[b] = True
    return Phi, JrP, bad


@njit(cache=True)
def remainder_update(Phi, JrP, G, Gn, t, Q, qr, g, eps, qlo, qhi, clip_lo, clip_hi, has_clip, upf, upf_q, eta):
    """G_{t+1} = [Phi G_t, diag(r)] into ``Gn`` (ring buffer of Q blocks of n columns) with
    r = up(qr + up(JrP g) + eps) (+ the boxed oldest block when the queue is full; JrP >= rad(A) + gamma |Phi|
    covers the slopes' radius and the rounding of Phi G). Returns the new g >= sum |G_{t+1}| per row (a sum
    of up to Q n terms, made an upper bound with ``upf_q``) and, with ``has_clip``, the elements whose box
    [qlo - g, qhi + g] is not inside [clip_lo, clip_hi]."""
    Bn, n, _ = G.shape
    w = t % Q
    used = min(t + 1, Q) * n
    prev = min(t, Q) * n
    gnew = np.empty((Bn, n))
    leave = np.zeros(Bn, dtype=np.bool_)
    for b in range(Bn):
        for i in range(n):
            row = Gn[b, i]
            for q in range(prev):
                row[q] = 0.0
            for j in range(n):
                f = Phi[b, i, j]
                src = G[b, j]
                for q in range(prev):
                    row[q] += f * src[q]
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += JrP[b, i, j] * g[b, j]
            rnew = qr[b, i] + _up(acc, upf, eta) + eps[i]
            if t >= Q:
                old = 0.0
                for q in range(w * n, (w + 1) * n):
                    old += abs(Gn[b, i, q])
                rnew = rnew + old
            rnew = _up(rnew, upf, eta)
            for q in range(w * n, (w + 1) * n):
                Gn[b, i, q] = 0.0
            Gn[b, i, w * n + i] = rnew
        for i in range(n):
            acc = 0.0
            for q in range(used):
                acc += abs(Gn[b, i, q])
            gi = _up(acc, upf_q, eta)
            gnew[b, i] = gi
            if has_clip and not (np.nextafter(qlo[b, i] - gi, -np.inf) >= clip_lo[i]
                                 and np.nextafter(qhi[b, i] + gi, np.inf) <= clip_hi[i]):
                leave[b] = True
    return gnew, leave


@njit(cache=True)
def tm_range(coef, rad, oddf, upf, eta):
    """Enclosures [lo, hi] (B, r) of the ranges of the TMs (coef (B, r, N), rad (B, r)) on the domain."""
    Bn, r, _ = coef.shape
    lo = np.empty((Bn, r))
    hi = np.empty((Bn, r))
    for b in range(Bn):
        for i in range(r):
            lo[b, i], hi[b, i] = _range_of(coef[b, i], rad[b, i], oddf, upf, eta)
    return lo, hi


@njit(cache=True)
def saturate(coef, rad, lo, hi, low, high, upf, eta):
    """TMs enclosing clip(h, low, high) for every h enclosed by (coef (B, r, N), rad (B, r)) whose range is
    enclosed by [lo, hi] (B, r); bounds (r,). Inside the bounds a TM is kept; otherwise either
    ``t + [min(0, high - hi), max(0, low - lo)]`` (clip(v) - v lies in it: keeps the dependence on z) or the
    constant hull of the clipped range, whichever is narrower. Returns new (coef, rad)."""
    Bn, r, N = coef.shape
    oc = coef.copy()
    orad = rad.copy()
    for b in range(Bn):
        for i in range(r):
            L = lo[b, i]
            H = hi[b, i]
            if L >= low[i] and H <= high[i]:
                continue
            # option a: the TM plus the clipped amount, as a centred interval ma +- ra
            add_hi = max(0.0, np.nextafter(low[i] - L, np.inf))
            add_lo = min(0.0, np.nextafter(high[i] - H, -np.inf))
            ma = add_lo * 0.5 + add_hi * 0.5
            ra = np.nextafter(max(add_hi - ma, ma - add_lo), np.inf)
            c0a = coef[b, i, 0] + ma
            rad_a = _up(rad[b, i] + ra + U * abs(c0a), upf, eta)
            wa = np.nextafter(H - L, np.inf) + 2.0 * ra
            # option b: the constant hull of the clipped range
            cl = min(max(L, low[i]), high[i])
            ch = min(max(H, low[i]), high[i])
            wb = ch - cl
            if wb <= wa:
                mid = cl * 0.5 + ch * 0.5
                if abs(mid) < np.inf:
                    mid = min(max(mid, cl), ch)
                elif abs(cl) < np.inf:
                    mid = cl
                elif abs(ch) < np.inf:
                    mid = ch
                else:
                    mid = 0.0
                for q in range(N):
                    oc[b, i, q] = 0.0
                oc[b, i, 0] = mid
                orad[b, i] = np.nextafter(max(ch - mid, mid - cl), np.inf)
            else:
                oc[b, i, 0] = c0a
                orad[b, i] = rad_a
    return oc, orad


# ------------------------------------------------------------------------------------------- intervals
@njit(cache=True)
def _pow_iv(x, n, up):
    """Upper (``up``) or lower bound of x**n for x >= 0 by square and multiply, every product rounded in that
    direction (``interval._pow_up`` / ``_pow_down``); NaN (0 * inf) gives 0."""
    r = 1.0
    base = x
    while n:
        if n & 1:
            r = np.nextafter(r * base, np.inf) if up else max(np.nextafter(r * base, -np.inf), 0.0)
        n >>= 1
        if n:
            base = np.nextafter(base * base, np.inf) if up else max(np.nextafter(base * base, -np.inf), 0.0)
    return 0.0 if r != r else r


@njit(cache=True)
def _iv_mul(alo, ahi, blo, bhi):
    """``Interval.__mul__``: the NaN of 0 * inf is skipped (that product is 0 for the real set)."""
    lo = np.inf
    hi = -np.inf
    nan = True
    for v in (alo * blo, alo * bhi, ahi * blo, ahi * bhi):
        if v == v:
            nan = False
            lo = min(lo, v)
            hi = max(hi, v)
    if nan:
        return 0.0, 0.0
    lo = np.nextafter(lo, -np.inf)
    hi = np.nextafter(hi, np.inf)
    return (0.0 if lo != lo else lo), (0.0 if hi != hi else hi)


@njit(cache=True)
def _iv_trig(lo, hi, is_sin):
    """``interval._trig`` for one interval: endpoints' values widened, +-1 where an extremum may lie inside."""
    if lo == hi and abs(lo) <= _TRIG_MAX:
        v = math.sin(lo) if is_sin else math.cos(lo)
        return max(_widen_lo(v), -1.0), min(_widen_hi(v), 1.0)
    slo = lo if abs(lo) < np.inf else 0.0
    shi = hi if abs(hi) < np.inf else 0.0
    flo = math.sin(slo) if is_sin else math.cos(slo)
    fhi = math.sin(shi) if is_sin else math.cos(shi)
    out_lo = max(_widen_lo(min(flo, fhi)), -1.0)
    out_hi = min(_widen_hi(max(flo, fhi)), 1.0)
    wide = not (abs(lo) <= _TRIG_MAX and abs(hi) <= _TRIG_MAX) or hi - lo >= 6.0
    if wide or _has_point(lo, hi, 1 if is_sin else 0):
        out_hi = 1.0
    if wide or _has_point(lo, hi, 3 if is_sin else 2):
        out_lo = -1.0
    return out_lo, out_hi


@njit(cache=True)
def run_interval_program(codes, a0, a1, ns, ivlo, ivhi, outputs, xlo, xhi, rows, cols, Jlo, Jhi):
    """Run an encoded program on intervals (``program.run_interval``) for a batch of input boxes
    xlo, xhi (B, n_in) and write output k into Jlo/Jhi[:, rows[k], cols[k]]. Returns the mask of elements
    where a reciprocal's argument contains 0."""
    Bn = xlo.shape[0]
    R = codes.shape[0]
    rlo = np.empty(R)
    rhi = np.empty(R)
    bad = np.zeros(Bn, dtype=np.bool_)
    for b in range(Bn):
        for i in range(R):
            c = codes[i]
            x = a0[i]
            lo = 0.0
            hi = 0.0
            if c == IN:
                lo = xlo[b, ns[i]]
                hi = xhi[b, ns[i]]
            elif c == CONST:
                lo = ivlo[i]
                hi = ivhi[i]
            elif c == ADD or c == ADDC or c == MUL or c == SCALE:
                # the second operand: a register (add, mul) or the op's constant interval (addc, scale)
                two_regs = c == ADD or c == MUL
                ylo = rlo[a1[i]] if two_regs else ivlo[i]
                yhi = rhi[a1[i]] if two_regs else ivhi[i]
                if c == ADD or c == ADDC:
                    lo = np.nextafter(rlo[x] + ylo, -np.inf)
                    hi = np.nextafter(rhi[x] + yhi, np.inf)
                    if lo != lo:  # inf + (-inf): only from unbounded operands, the sum is unbounded
                        lo = -np.inf
                    if hi != hi:
                        hi = np.inf
                else:
                    lo, hi = _iv_mul(rlo[x], rhi[x], ylo, yhi)
            elif c == POW:
                e = ns[i]
                xl = rlo[x]
                xh = rhi[x]
                al = abs(xl)
                ah = abs(xh)
                if e % 2 == 0:
                    mig = 0.0 if (xl <= 0.0 and xh >= 0.0) else min(al, ah)
                    lo = _pow_iv(mig, e, False)
                    hi = _pow_iv(max(al, ah), e, True)
                else:
                    lo = _pow_iv(al, e, False) if xl >= 0.0 else -_pow_iv(al, e, True)
                    hi = _pow_iv(ah, e, True) if xh >= 0.0 else -_pow_iv(ah, e, False)
            elif c == RECIP:
                xl = rlo[x]
                xh = rhi[x]
                if xl <= 0.0 and xh >= 0.0:
                    bad[b] = True
                    lo = -np.inf
                    hi = np.inf
                else:
                    lo = np.nextafter(1.0 / xh, -np.inf)
                    hi = np.nextafter(1.0 / xl, np.inf)
            elif c == SIN or c == COS:
                lo, hi = _iv_trig(rlo[x], rhi[x], c == SIN)
            else:  # EXP
                el = np.exp(rlo[x])
                eh = np.exp(rhi[x])
                lo = max(_widen_lo(el), 0.0)
                hi = _widen_hi(eh)
            rlo[i] = lo
            rhi[i] = hi
        for k in range(outputs.shape[0]):
            Jlo[b, rows[k], cols[k]] = rlo[outputs[k]]
            Jhi[b, rows[k], cols[k]] = rhi[outputs[k]]
    return bad
