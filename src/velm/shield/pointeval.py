"""Sound enclosure of F(s, a) = f(s, a) + [-eps, eps] at a point, fast enough for a per-step shield.

Each next-state expression is compiled once into a straight-line program over interval registers (shared
sub-expressions are computed once). Two interpreters run it: a scalar one on Python floats (one state, a few
microseconds) and a vectorised numpy one (a batch of states). The true real-number value of f at the given
point lies inside the result; the rule of each operation, with the assumptions of :mod:`velm.rounding`:

- ``+``, ``*``, ``1/x``, ``sqrt``, integer powers (repeated ``*``): correctly rounded (assumption 1), so
  :func:`~velm.rounding.down` / :func:`~velm.rounding.up` of the nearest result bound the exact one.
- ``exp``, ``tanh``, ``log`` (monotone): :func:`~velm.rounding.libm_lo` of f(lo) and
  :func:`~velm.rounding.libm_hi` of f(hi), i.e. ``LIBM_REL |v| + TINY`` and one ulp outward (assumption 2, the
  same ``LIBM_ULPS`` for ``math`` and numpy's SIMD kernels), clamped to the function's range.
- ``sin``, ``cos`` on [a, b]: |sin x - sin a| <= b - a, so the libm enclosure of sin(a) widened by
  ``up(b - a)``; [-1, 1] when the width is >= 6 or an endpoint is beyond ``TRIG_MAX`` (assumption 2).
- ``abs``, ``min``, ``max``: exact on doubles.
- constants: exact rationals and sympy Floats by :func:`~velm.rounding.enclose_rational` (the two doubles around
  them); other constants (pi, sqrt(2), ...) from 60 significant digits, widened by one more double each side
  (the 60-digit error is far below one ulp).
- F = f + [-eps, eps]: ``down(lo - eps)``, ``up(hi + eps)``; a NaN bound becomes the whole line.

Two evaluators, one set of rules. Where the model uses only the reach program's ops (+ - * /, integer powers,
sin, cos, exp: every model the verifier can verify), the enclosure runs the reach engine's own compiled interval
kernel, :func:`velm.reach.jit.run_interval_program`, on the point, once the program is long enough for the
kernel to be the faster one (``COMPILED_FROM``: cartpole's 31 operations take 6 µs per state against 16 µs
in the scalar interpreter; obstacle's 8 take 5 µs in the interpreter, 6 in the kernel). The scalar and vector
interpreters here are kept for short programs and for the ``sqrt``, ``tanh``, ``log``, ``abs``, ``min`` and
``max`` that a shielded model may also contain. Both are written with :mod:`velm.rounding`'s helpers and
tested against arb.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Callable, Sequence

import numpy as np
import sympy
from numba import njit

from velm.errors import ExpressionError
from velm.reach import jit
from velm.reach.jit import run_interval_program
from velm.reach.program import compile_program
from velm.rounding import (TRIG_MAX, down, enclose_rational, libm_hi, libm_lo, next_down, next_up, up, widen_hi,
                           widen_lo)

__all__ = ["PointEnclosure"]

_INF = math.inf
#: from this many operations on, the compiled kernel is the faster evaluator of one point (its call costs about
#: 5 µs, the interpreter about 0.35 µs per operation: measured on the ten benchmarks' models)
COMPILED_FROM = 16
#: from this argument width on, sin and cos get [-1, 1] directly (the Lipschitz bound v +- width is no tighter
#: beyond width 2; either bound is sound)
_TRIG_FULL_WIDTH = 6.0


def _const_of(e: sympy.Expr) -> tuple[float, float] | None:
    """Enclosure of a numeric sympy constant, or None if e is not a number."""
    if isinstance(e, (sympy.Integer, sympy.Rational)):
        return enclose_rational(Fraction(int(e.p), int(e.q)))
    if isinstance(e, sympy.Float):
        return enclose_rational(Fraction(*sympy.Rational(e).as_numer_denom()))
    if e.is_number and e.free_symbols == set():
        # pi, E, sqrt(2), ...: evaluate with 60 digits and widen by far more than that error
        v = sympy.N(e, 60)
        if not v.is_real:
            raise ExpressionError(f"constant {e} is not real")
        q = Fraction(str(sympy.Rational(v)))
        lo, hi = enclose_rational(q)
        return down(lo), up(hi)
    return None


class _Program:
    """Straight-line program: registers 0..k-1 are inputs, then constants, then instructions."""

    def __init__(self, exprs: Sequence[sympy.Expr], inputs: Sequence[sympy.Symbol]):
        self.n_inputs = len(inputs)
        self.code: list[tuple] = []  # (op, dest, args...)
        self._memo: dict[sympy.Expr, int] = {s: i for i, s in enumerate(inputs)}
        self._const_regs: dict[tuple[float, float], int] = {}
        self._next = self.n_inputs
        self.outputs = [self._emit(e) for e in exprs]
        self.n_regs = self._next

    def _new(self) -> int:
        r = self._next
        self._next += 1
        return r

    def _const(self, c: tuple[float, float]) -> int:
        if c not in self._const_regs:
            r = self._new()
            self._const_regs[c] = r
            self.code.append(("const", r, c))
        return self._const_regs[c]

    def _op(self, op: str, *args) -> int:
        r = self._new()
        self.code.append((op, r, *args))
        return r

    def _emit(self, e: sympy.Expr) -> int:
        if e in self._memo:
            return self._memo[e]
        c = _const_of(e)
        if c is not None:
            r = self._const(c)
        elif isinstance(e, sympy.Symbol):
            raise ExpressionError(f"unknown variable {e} in a model expression")
        elif isinstance(e, sympy.Add):
            args = [self._emit(a) for a in e.args]
            r = args[0]
            for a in args[1:]:
                r = self._op("add", r, a)
        elif isinstance(e, sympy.Mul):
            args = [self._emit(a) for a in e.args]
            r = args[0]
            for a in args[1:]:
                r = self._op("mul", r, a)
        elif isinstance(e, sympy.Pow):
            base, ex = e.args
            if ex.is_Integer:
                k = int(ex)
                b = self._emit(base)
                if k == 0:
                    r = self._const((1.0, 1.0))
                else:
                    r = b if abs(k) == 1 else self._op("pow", b, abs(k))
                    if k < 0:
                        r = self._op("recip", r)
            elif ex == sympy.Rational(1, 2):
                r = self._op("sqrt", self._emit(base))
            elif ex == sympy.Rational(-1, 2):
                r = self._op("recip", self._op("sqrt", self._emit(base)))
            else:
                raise ExpressionError(f"unsupported power {e}: only integer exponents and square roots")
        elif isinstance(e, (sympy.sin, sympy.cos, sympy.exp, sympy.tanh, sympy.Abs)):
            name = {sympy.sin: "sin", sympy.cos: "cos", sympy.exp: "exp", sympy.tanh: "tanh",
                    sympy.Abs: "abs"}[type(e)]
            r = self._op(name, self._emit(e.args[0]))
        elif isinstance(e, sympy.log) and len(e.args) == 1:
            r = self._op("log", self._emit(e.args[0]))
        elif isinstance(e, (sympy.Min, sympy.Max)):
            name = "min" if isinstance(e, sympy.Min) else "max"
            args = [self._emit(a) for a in e.args]
            r = args[0]
            for a in args[1:]:
                r = self._op(name, r, a)
        else:
            raise ExpressionError(f"the shield cannot enclose {type(e).__name__} in {e}")
        self._memo[e] = r
        return r


# ---------------------------------------------------------------------- scalar interval kernels

def _s_mul(a, b, c, d):
    if a >= 0.0 and c >= 0.0:  # the common case of positive intervals: no min/max needed
        lo, hi = a * c, b * d
    else:
        p = (a * c, a * d, b * c, b * d)
        lo, hi = min(p), max(p)
    if lo != lo or hi != hi:  # nan from 0 * inf
        return -_INF, _INF
    return down(lo), up(hi)


def _s_pow_nonneg(a: float, b: float, k: int):
    lo, hi = a, b
    for _ in range(k - 1):
        lo = down(lo * a)
        hi = up(hi * b)
    return max(lo, 0.0), hi


def _s_pow(a, b, k):
    if k % 2 == 1:
        # odd powers are monotone: bound each endpoint
        if a >= 0:
            lo, _ = _s_pow_nonneg(a, a, k)
        else:
            _, m = _s_pow_nonneg(-a, -a, k)
            lo = -m
        if b >= 0:
            _, hi = _s_pow_nonneg(b, b, k)
        else:
            m, _ = _s_pow_nonneg(-b, -b, k)
            hi = -m
        return lo, hi
    if a >= 0:
        return _s_pow_nonneg(a, b, k)
    if b <= 0:
        return _s_pow_nonneg(-b, -a, k)
    return 0.0, _s_pow_nonneg(0.0, max(-a, b), k)[1]


def _s_trig(fn, a, b):
    if not (abs(a) <= TRIG_MAX and abs(b) <= TRIG_MAX) or b - a >= _TRIG_FULL_WIDTH:
        return -1.0, 1.0
    v = fn(a)
    w = up(b - a)  # |sin x - sin a| <= |x - a| <= b - a
    return max(-1.0, down(libm_lo(v) - w)), min(1.0, up(libm_hi(v) + w))


def _s_mono(fn, a, b, lo_clamp=-_INF, hi_clamp=_INF):
    try:
        va = fn(a)
    except (OverflowError, ValueError):
        va = -_INF
    try:
        vb = fn(b)
    except (OverflowError, ValueError):
        vb = _INF
    return max(libm_lo(va), lo_clamp), min(libm_hi(vb), hi_clamp)


def _scalar_kernel(op: str, dest: int, args: tuple) -> Callable[[list, list], None]:
    """A closure that computes one instruction in place on the register lists (fast paths for + and *)."""
    if op == "add":
        i, j = args

        def add(L, U):
            L[dest] = down(L[i] + L[j])
            U[dest] = up(U[i] + U[j])
        return add
    if op == "mul":
        i, j = args

        def mul(L, U):
            L[dest], U[dest] = _s_mul(L[i], U[i], L[j], U[j])
        return mul

    def other(L, U):
        L[dest], U[dest] = _scalar_step(op, args, L, U)
    return other


def _scalar_step(op, args, L, U):
    """Compute one instruction on scalar registers; returns (lo, hi)."""
    if op == "add":
        i, j = args
        return down(L[i] + L[j]), up(U[i] + U[j])
    if op == "mul":
        i, j = args
        return _s_mul(L[i], U[i], L[j], U[j])
    if op == "pow":
        i, k = args
        return _s_pow(L[i], U[i], k)
    if op == "recip":
        (i,) = args
        a, b = L[i], U[i]
        if a > 0 or b < 0:
            return down(1.0 / b), up(1.0 / a)
        return -_INF, _INF
    if op == "sqrt":
        (i,) = args
        a, b = L[i], U[i]
        if b < 0 or b != b:
            return -_INF, _INF  # not real anywhere: no information (the test F in B then fails)
        return (down(math.sqrt(a)) if a > 0 else 0.0), up(math.sqrt(b)) if b < _INF else _INF
    if op == "sin":
        (i,) = args
        return _s_trig(math.sin, L[i], U[i])
    if op == "cos":
        (i,) = args
        return _s_trig(math.cos, L[i], U[i])
    if op == "exp":
        (i,) = args
        return _s_mono(math.exp, L[i], U[i], 0.0)
    if op == "tanh":
        (i,) = args
        return _s_mono(math.tanh, L[i], U[i], -1.0, 1.0)
    if op == "log":
        (i,) = args
        if U[i] <= 0:
            return -_INF, _INF
        return _s_mono(lambda x: math.log(x) if x > 0 else -_INF, L[i], U[i])
    if op == "abs":
        (i,) = args
        a, b = L[i], U[i]
        if a >= 0:
            return a, b
        if b <= 0:
            return -b, -a
        return 0.0, max(-a, b)
    if op == "min":
        i, j = args
        return min(L[i], L[j]), min(U[i], U[j])
    if op == "max":
        i, j = args
        return max(L[i], L[j]), max(U[i], U[j])
    raise ExpressionError(f"internal: unknown op {op}")  # pragma: no cover


# ---------------------------------------------------------------------- vector interval kernels

def _v_mul(a, b, c, d):
    with np.errstate(invalid="ignore", over="ignore"):
        p = np.stack([a * c, a * d, b * c, b * d])
    lo, hi = p.min(axis=0), p.max(axis=0)
    bad = np.isnan(lo) | np.isnan(hi)
    lo, hi = next_down(lo), next_up(hi)
    return np.where(bad, -np.inf, lo), np.where(bad, np.inf, hi)


def _v_pow_nonneg(a, b, k):
    lo, hi = a, b
    with np.errstate(over="ignore"):
        for _ in range(k - 1):
            lo = next_down(lo * a)
            hi = next_up(hi * b)
    return np.maximum(lo, 0.0), hi


def _v_pow(a, b, k):
    if k % 2 == 1:
        # odd powers are monotone: enclose |a|^k and |b|^k, then restore the signs
        la, ua = _v_pow_nonneg(np.abs(a), np.abs(a), k)
        lb, ub = _v_pow_nonneg(np.abs(b), np.abs(b), k)
        return np.where(a >= 0, la, -ua), np.where(b >= 0, ub, -lb)
    m_lo = np.where(a >= 0, a, np.where(b <= 0, -b, 0.0))
    m_hi = np.maximum(np.abs(a), np.abs(b))
    return _v_pow_nonneg(m_lo, m_hi, k)


def _v_trig(fn, a, b):
    with np.errstate(invalid="ignore"):
        v = fn(a)
        w = next_up(b - a)
        lo = np.maximum(-1.0, next_down(widen_lo(v) - w))
        hi = np.minimum(1.0, next_up(widen_hi(v) + w))
    wide = ~(np.abs(a) <= TRIG_MAX) | ~(np.abs(b) <= TRIG_MAX) | ~(b - a < _TRIG_FULL_WIDTH)
    return np.where(wide, -1.0, lo), np.where(wide, 1.0, hi)


def _v_mono(fn, a, b, lo_clamp=-np.inf, hi_clamp=np.inf):
    with np.errstate(all="ignore"):
        lo, hi = widen_lo(fn(a)), widen_hi(fn(b))
    lo = np.where(np.isnan(lo), -np.inf, lo)
    hi = np.where(np.isnan(hi), np.inf, hi)
    return np.maximum(lo, lo_clamp), np.minimum(hi, hi_clamp)


def _vector_step(op, args, L, U):
    if op == "add":
        i, j = args
        with np.errstate(invalid="ignore"):
            lo, hi = next_down(L[i] + L[j]), next_up(U[i] + U[j])
        return np.where(np.isnan(lo), -np.inf, lo), np.where(np.isnan(hi), np.inf, hi)
    if op == "mul":
        i, j = args
        return _v_mul(L[i], U[i], L[j], U[j])
    if op == "pow":
        i, k = args
        return _v_pow(L[i], U[i], k)
    if op == "recip":
        (i,) = args
        a, b = L[i], U[i]
        ok = (a > 0) | (b < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            lo, hi = next_down(1.0 / b), next_up(1.0 / a)
        return np.where(ok, lo, -np.inf), np.where(ok, hi, np.inf)
    if op == "sqrt":
        (i,) = args
        a, b = L[i], U[i]
        with np.errstate(invalid="ignore"):
            lo = np.where(a > 0, next_down(np.sqrt(np.maximum(a, 0.0))), 0.0)
            hi = next_up(np.sqrt(np.maximum(b, 0.0)))
        bad = ~(b >= 0)
        return np.where(bad, -np.inf, lo), np.where(bad, np.inf, hi)
    if op == "sin":
        (i,) = args
        return _v_trig(np.sin, L[i], U[i])
    if op == "cos":
        (i,) = args
        return _v_trig(np.cos, L[i], U[i])
    if op == "exp":
        (i,) = args
        return _v_mono(np.exp, L[i], U[i], 0.0)
    if op == "tanh":
        (i,) = args
        return _v_mono(np.tanh, L[i], U[i], -1.0, 1.0)
    if op == "log":
        (i,) = args
        a, b = L[i], U[i]
        lo, hi = _v_mono(np.log, np.where(a > 0, a, 0.0), np.where(b > 0, b, 1.0))
        bad = ~(b > 0)
        return np.where(bad, -np.inf, lo), np.where(bad, np.inf, hi)
    if op == "abs":
        (i,) = args
        a, b = L[i], U[i]
        lo = np.where(a >= 0, a, np.where(b <= 0, -b, 0.0))
        return lo, np.maximum(np.abs(a), np.abs(b))
    if op == "min":
        i, j = args
        return np.minimum(L[i], L[j]), np.minimum(U[i], U[j])
    if op == "max":
        i, j = args
        return np.maximum(L[i], L[j]), np.maximum(U[i], U[j])
    raise ExpressionError(f"internal: unknown op {op}")  # pragma: no cover


class PointEnclosure:
    """Compiled sound enclosure of ``F(s, a) = clip(f(s, a) + [-eps, eps])`` for a :class:`SymbolicModel`.

    ``state_clip`` (low, high arrays or None) applies the environment's state clipping to the set (clipping is
    monotone, so clipping the bounds is exact).
    """

    def __init__(self, model, state_clip: tuple[np.ndarray, np.ndarray] | None = None, *,
                 compiled: bool | None = None):
        """``compiled``: run the reach engine's compiled interval kernel where the model's ops allow it (True),
        never (False), or where it is also the faster one: programs of at least ``COMPILED_FROM`` operations
        (None)."""
        self.n_state, self.n_action = model.n_state, model.n_action
        n = self.n_state
        self._rows, self._cols = np.arange(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        self._prog = _Program(list(model.exprs), list(model.symbols))
        self.eps = [float(e) for e in model.eps]
        self._eps_arr = np.asarray(model.eps, dtype=float)
        if state_clip is not None:
            lo, hi = state_clip
            self.clip = (np.broadcast_to(np.asarray(lo, float), (self.n_state,)).copy(),
                         np.broadcast_to(np.asarray(hi, float), (self.n_state,)).copy())
            self._clip_lists = (self.clip[0].tolist(), self.clip[1].tolist())
            self._clip_lo, self._clip_hi = self.clip
        else:
            self.clip = None
            self._clip_lo, self._clip_hi = np.full(n, -np.inf), np.full(n, np.inf)
        # scalar program with constants folded into the register file once
        self._scalar_code: list[tuple[str, int, tuple]] = []
        self._L0 = [0.0] * self._prog.n_regs
        self._U0 = [0.0] * self._prog.n_regs
        self._const_regs: list[int] = []
        for ins in self._prog.code:
            op, dest, *args = ins
            if op == "const":
                self._L0[dest], self._U0[dest] = args[0]
                self._const_regs.append(dest)
            else:
                self._scalar_code.append((op, dest, tuple(args)))
        self._kernels = [_scalar_kernel(op, dest, args) for op, dest, args in self._scalar_code]
        wanted = compiled if compiled is not None else len(self._scalar_code) >= COMPILED_FROM
        self._kernel = _reach_kernel(model) if wanted else None
        self._outputs = self._prog.outputs
        self._n_in = self._prog.n_inputs

    @property
    def n_instructions(self) -> int:
        return len(self._scalar_code)

    @property
    def compiled(self) -> bool:
        """Whether the reach engine's compiled kernel evaluates the enclosure."""
        return self._kernel is not None

    def _run_kernel(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """f on the points X (B, n_in) as degenerate boxes, by the reach engine's interval kernel."""
        B = X.shape[0]
        Jlo, Jhi = np.empty((B, self.n_state, 1)), np.empty((B, self.n_state, 1))
        jit.run_interval_program(*self._kernel, X, X, self._rows, self._cols, Jlo, Jhi)
        return Jlo[:, :, 0], Jhi[:, :, 0]

    def enclose_f(self, s: Sequence[float], a: Sequence[float]) -> tuple[list[float], list[float]]:
        """Sound bounds of f(s, a) (without eps) at one point, as two lists."""
        if self._kernel is not None:
            flo, fhi = self._run_kernel(np.array([[*s, *a]], dtype=float))
            return flo[0].tolist(), fhi[0].tolist()
        L = list(self._L0)
        U = list(self._U0)
        vals = [*map(float, s), *map(float, a)]
        L[:len(vals)] = vals
        U[:len(vals)] = vals
        for kernel in self._kernels:
            kernel(L, U)
        return [L[r] for r in self._outputs], [U[r] for r in self._outputs]

    def bounds(self, s: Sequence[float], a: Sequence[float]) -> tuple[list[float], list[float]]:
        """Sound bounds of F(s, a) for one state and action, as two lists of floats."""
        if self._kernel is not None:   # f, eps, NaN and clip in one compiled call
            x = np.array([*s, *a], dtype=float)
            lo, hi = _point_bounds(*self._kernel, x, self._rows, self._cols, self._eps_arr, self._clip_lo,
                                    self._clip_hi)
            return lo.tolist(), hi.tolist()
        flo, fhi = self.enclose_f(s, a)
        lo = [down(x - e) if e else x for x, e in zip(flo, self.eps)]
        hi = [up(x + e) if e else x for x, e in zip(fhi, self.eps)]
        lo = [-_INF if x != x else x for x in lo]
        hi = [_INF if x != x else x for x in hi]
        if self.clip is not None:
            cl, ch = self._clip_lists
            lo = [min(max(x, a_), b_) for x, a_, b_ in zip(lo, cl, ch)]
            hi = [min(max(x, a_), b_) for x, a_, b_ in zip(hi, cl, ch)]
        return lo, hi

    def __call__(self, s: Sequence[float], a: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Sound bounds (lo, hi), each of shape (n,), of F(s, a) for one state and action."""
        lo, hi = self.bounds(s, a)
        return np.array(lo), np.array(hi)

    def batch(self, S: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sound bounds (lo, hi), each (B, n), of F(S[k], A[k]) for a batch."""
        S = np.asarray(S, dtype=float)
        A = np.asarray(A, dtype=float)
        if self._kernel is not None:
            flo, fhi = self._run_kernel(np.ascontiguousarray(np.concatenate([S, A], axis=1)))
        else:
            flo, fhi = self._vector_f(S, A)
        eps = self._eps_arr
        with np.errstate(invalid="ignore"):
            lo = np.where(eps > 0, next_down(flo - eps), flo)
            hi = np.where(eps > 0, next_up(fhi + eps), fhi)
        lo = np.where(np.isnan(lo), -np.inf, lo)
        hi = np.where(np.isnan(hi), np.inf, hi)
        if self.clip is not None:
            lo = np.clip(lo, *self.clip)
            hi = np.clip(hi, *self.clip)
        return lo, hi

    def _vector_f(self, S: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """f on a batch by the vector interpreter."""
        B = S.shape[0]
        L: list = [None] * self._prog.n_regs
        U: list = [None] * self._prog.n_regs
        for k in range(self.n_state):
            L[k] = U[k] = S[:, k]
        for j in range(self.n_action):
            L[self.n_state + j] = U[self.n_state + j] = A[:, j]
        for r in self._const_regs:
            L[r], U[r] = np.full(B, self._L0[r]), np.full(B, self._U0[r])
        for op, dest, args in self._scalar_code:
            L[dest], U[dest] = _vector_step(op, args, L, U)
        return np.stack([L[r] for r in self._outputs], axis=-1), np.stack([U[r] for r in self._outputs], axis=-1)


def _reach_kernel(model) -> tuple | None:
    """The encoded reach program of the model's expressions, or None where it uses an op the program lacks."""
    try:
        return jit.encode_program(compile_program(list(model.exprs), list(model.symbols)))
    except ExpressionError:
        return None


@njit(cache=True)
def _point_bounds(codes, a0, a1, ns, ivlo, ivhi, outputs, x, rows, cols, eps, clip_lo, clip_hi):
    """:meth:`PointEnclosure.bounds` in one compiled call: f at the point ``x`` (the reach engine's interval
    kernel on a degenerate box, output i written to entry (``rows[i]``, ``cols[i]``) = (i, 0)), then the same
    steps as the list path: ``[down(flo - eps), up(fhi + eps)]`` where eps > 0, a NaN end replaced by the
    infinite one, the ends clipped to [clip_lo, clip_hi] (infinite: no clip)."""
    n = eps.shape[0]
    X = x.reshape(1, x.shape[0])
    Jlo = np.empty((1, n, 1))
    Jhi = np.empty((1, n, 1))
    run_interval_program(codes, a0, a1, ns, ivlo, ivhi, outputs, X, X, rows, cols, Jlo, Jhi)
    lo = np.empty(n)
    hi = np.empty(n)
    for i in range(n):
        a, b = Jlo[0, i, 0], Jhi[0, i, 0]
        if eps[i] != 0.0:
            a = np.nextafter(a - eps[i], -np.inf)
            b = np.nextafter(b + eps[i], np.inf)
        if a != a:
            a = -np.inf
        if b != b:
            b = np.inf
        lo[i] = min(max(a, clip_lo[i]), clip_hi[i])
        hi[i] = min(max(b, clip_lo[i]), clip_hi[i])
    return lo, hi
