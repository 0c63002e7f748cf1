"""The exact oracle shared by the interval and Taylor-model tests: a sympy expression evaluated in
python-flint ``arb`` ball arithmetic (the callers set the working precision, 200 bits)."""

from __future__ import annotations

import numpy as np
import sympy
from flint import arb


def arb_eval(e: sympy.Expr, env: dict) -> arb:
    if e.is_Symbol:
        return env[e]
    if e.is_Rational:
        return arb(int(e.p)) / int(e.q)
    if e is sympy.pi:
        return arb.pi()
    if e.is_Add:
        out = arb(0)
        for a in e.args:
            out += arb_eval(a, env)
        return out
    if e.is_Mul:
        out = arb(1)
        for a in e.args:
            out *= arb_eval(a, env)
        return out
    if e.is_Pow:
        b, ex = e.args
        if ex.is_Integer:
            return arb_eval(b, env) ** int(ex)
        if ex == sympy.Rational(1, 2):
            return arb_eval(b, env).sqrt()
        return arb_eval(b, env) ** arb_eval(ex, env)
    if isinstance(e, sympy.Piecewise):
        for val, cond in e.args:
            if cond is sympy.true or bool(cond.subs({k: float(v.mid()) for k, v in env.items()})):
                return arb_eval(val, env)
    f = {sympy.sin: arb.sin, sympy.cos: arb.cos, sympy.exp: arb.exp, sympy.tanh: arb.tanh,
         sympy.Abs: lambda a: abs(a)}.get(e.func)
    if f is not None:
        return f(arb_eval(e.args[0], env))
    if e.func in (sympy.Max, sympy.Min):
        vals = [arb_eval(a, env) for a in e.args]
        mids = [float(v.mid()) for v in vals]
        return vals[int(np.argmax(mids) if e.func is sympy.Max else np.argmin(mids))]
    raise NotImplementedError(e)


def poly_arb(Bs, coef: np.ndarray, z: np.ndarray) -> arb:
    """The polynomial with coefficients ``coef`` over the monomials of basis ``Bs`` at the point z, in arb."""
    total = arb(0)
    zs = [arb(float(v)) for v in z]
    for c, e in zip(coef, Bs.exponents):
        if c == 0:
            continue
        term = arb(float(c))
        for zi, ei in zip(zs, e):
            if ei:
                term *= zi ** int(ei)
        total += term
    return total
