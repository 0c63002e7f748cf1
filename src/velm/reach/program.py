"""Compile sympy expressions once into a straight-line program (run by the kernels of ``velm.reach.jit``).

Common subexpressions are shared (``sympy.cse`` plus structural memoisation), numeric factors and terms are
folded into one enclosing interval per node (exact rationals and sympy Floats are enclosed soundly, other
constants such as pi through :func:`velm.interval.eval_sympy`). :func:`velm.reach.jit.encode_program` turns a
program into the flat arrays the kernels run: on Taylor models (``run_program``, a ``linear_head`` program)
or on intervals (``run_interval_program``).

Supported nodes: + - * /, integer powers, sin, cos, exp. Anything else raises ``ExpressionError`` with the
offending sub-expression, at compile time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import sympy

from velm.errors import ExpressionError
from velm.expr import as_sympy
from velm.interval import Interval, eval_sympy
from velm.rounding import gamma

__all__ = ["Program", "compile_program", "head_tables"]


@dataclass
class Op:
    code: str  # in, const, add, addc, mul, scale, pow, recip, sin, cos, exp
    args: tuple[int, ...] = ()
    n: int = 0
    iv: Interval | None = None
    mid: float = 0.0
    rad: float = 0.0


@dataclass
class Program:
    """A straight-line program: ``ops[i]`` writes register i; ``outputs`` are register indices."""

    ops: list[Op]
    outputs: list[int]
    n_inputs: int
    exprs: list = field(default_factory=list)  # the compiled sympy expressions
    #: with ``linear_head``: output i = lin[i] . inputs + const[i] + (register rest[i], or nothing if -1)
    lin_mid: np.ndarray | None = None
    lin_rad: np.ndarray | None = None
    const_mid: np.ndarray | None = None
    const_rad: np.ndarray | None = None
    rest: list[int] | None = None
    #: the upper-rounded head tables (:func:`head_tables`) and the kernels' encoding, computed on first use
    head: dict | None = None
    encoded: tuple | None = None

    def __len__(self) -> int:
        return len(self.ops)

    @property
    def texts(self) -> list[str]:
        """The expressions as text (computed on demand: printing large expressions is slow)."""
        return [str(e) for e in self.exprs]


def _const_interval(e: sympy.Expr) -> Interval:
    iv = eval_sympy(e, {})
    if not (np.isfinite(iv.lo) and np.isfinite(iv.hi)):
        raise ExpressionError(f"constant {e} is not finite")
    return iv


def compile_program(exprs: Sequence[sympy.Expr], inputs: Sequence[sympy.Symbol], *,
                    linear_head: bool = False) -> Program:
    """Compile ``exprs`` (functions of ``inputs``) into one shared straight-line program.

    With ``linear_head`` the terms ``c * input`` and the constants of each output's top-level sum are kept
    apart as an exact-rational matrix (applied as one matrix product by the kernel ``run_program``); only the
    remaining terms become ops."""
    exprs = [as_sympy(e) for e in exprs]
    by_name = {s.name: i for i, s in enumerate(inputs)}
    ops: list[Op] = [Op("in", n=i) for i in range(len(inputs))]
    memo: dict[sympy.Basic, int] = {}
    for i, s in enumerate(inputs):
        memo[s] = i
    repl, reduced = sympy.cse(exprs, symbols=sympy.numbered_symbols("_cse"), order="none")

    def emit(op: Op) -> int:
        if op.iv is not None:
            op.mid = float(op.iv.mid)
            op.rad = float(op.iv.rad) if op.iv.hi != op.iv.lo else 0.0
        ops.append(op)
        return len(ops) - 1

    def walk(e: sympy.Basic) -> int:
        hit = memo.get(e)
        if hit is not None:
            return hit
        r = node(e)
        memo[e] = r
        return r

    def split_consts(args) -> tuple[list[sympy.Basic], list[sympy.Basic]]:
        consts, rest = [], []
        for a in args:
            (rest if a.free_symbols else consts).append(a)
        return consts, rest

    def node(e: sympy.Basic) -> int:
        if e.is_Symbol:
            if e.name in by_name:
                return by_name[e.name]
            raise ExpressionError(f"unknown variable {e} (inputs: {', '.join(by_name)})")
        if not e.free_symbols:
            return emit(Op("const", iv=_const_interval(e)))
        if e.is_Add:
            consts, rest = split_consts(e.args)
            regs = tuple(walk(a) for a in rest)
            r = regs[0] if len(regs) == 1 else emit(Op("add", regs))
            if consts:
                r = emit(Op("addc", (r,), iv=_const_interval(sympy.Add(*consts))))
            return r
        if e.is_Mul:
            consts, rest = split_consts(e.args)
            regs = tuple(walk(a) for a in rest)
            r = regs[0] if len(regs) == 1 else emit(Op("mul", regs))
            if consts:
                r = emit(Op("scale", (r,), iv=_const_interval(sympy.Mul(*consts))))
            return r
        if e.is_Pow:
            base, ex = e.args
            if ex.is_Integer:
                n = int(ex)
                b = walk(base)
                if n == 0:
                    return emit(Op("const", iv=Interval(1.0, 1.0)))
                r = b if abs(n) == 1 else walk_pow(base, abs(n))
                return emit(Op("recip", (r,))) if n < 0 else r
            raise ExpressionError(f"reachability supports integer powers only, got {e}")
        fn = {sympy.sin: "sin", sympy.cos: "cos", sympy.exp: "exp"}.get(e.func)
        if fn is not None:
            return emit(Op(fn, (walk(e.args[0]),)))
        raise ExpressionError(
            f"reachability does not support {e.func.__name__} (in {e}); supported: + - * /, integer powers, "
            "sin, cos, exp"
        )

    def walk_pow(base: sympy.Basic, n: int) -> int:
        key = sympy.Pow(base, n, evaluate=False)
        hit = memo.get(key)
        if hit is not None:
            return hit
        r = emit(Op("pow", (walk(base),), n=n))
        memo[key] = r
        return r

    for sym, sub in repl:
        memo[sym] = walk(sub)
    if not linear_head:
        outputs = [walk(e) for e in reduced]
        return Program(ops, outputs, len(inputs), list(exprs))
    n_out, n_in = len(reduced), len(inputs)
    lin = [[sympy.Integer(0)] * n_in for _ in range(n_out)]
    consts = [sympy.Integer(0)] * n_out
    rest: list[int] = []
    for i, e in enumerate(reduced):
        others = []
        for term in sympy.Add.make_args(e):
            coeff, factor = term.as_coeff_Mul()
            if not term.free_symbols:
                consts[i] += term
            elif factor.is_Symbol and factor.name in by_name and factor in memo and memo[factor] < n_in:
                lin[i][by_name[factor.name]] += coeff
            else:
                others.append(term)
        rest.append(walk(sympy.Add(*others)) if others else -1)
    ivs = [[_const_interval(c) if c != 0 else Interval(0.0, 0.0) for c in row] for row in lin]
    lin_mid = np.array([[float(iv.mid) for iv in row] for row in ivs]).reshape(n_out, n_in)
    lin_rad = np.array([[float(iv.rad) if iv.hi != iv.lo else 0.0 for iv in row] for row in ivs]).reshape(n_out, n_in)
    civ = [_const_interval(c) if c != 0 else Interval(0.0, 0.0) for c in consts]
    const_mid = np.array([float(iv.mid) for iv in civ])
    const_rad = np.array([float(iv.rad) if iv.hi != iv.lo else 0.0 for iv in civ])
    return Program(ops, [], n_in, list(exprs), lin_mid, lin_rad, const_mid, const_rad, rest)


def head_tables(prog: Program) -> dict:
    """Upper-rounded matrices of the linear head (``gamma |L_m| + L_r`` and ``|L_m| + L_r``, transposed),
    computed once per program."""
    tab = prog.head
    if tab is None:
        aL = np.abs(prog.lin_mid)
        g = gamma(prog.n_inputs + 1)
        a_sum = np.nextafter(np.nextafter(g * aL, np.inf) + prog.lin_rad, np.inf)
        a_rad = np.nextafter(aL + prog.lin_rad, np.inf)
        rest_idx = [i for i, r in enumerate(prog.rest) if r >= 0]
        tab = dict(A_sum=np.ascontiguousarray(a_sum.T), A_rad=np.ascontiguousarray(a_rad.T), const_rad=prog.const_rad,
                   rest_idx=rest_idx)
        prog.head = tab
    return tab
