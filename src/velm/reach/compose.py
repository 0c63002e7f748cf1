"""A compiled model moved into linear coordinates z = T s at the program level: z' = T f(T^-1 z, a).

The change of coordinates is applied to the compiled programs of f and of its Jacobian (``compile_model``), not
to sympy expressions: the model is compiled once and every set of coordinates costs a few exact rational matrix
products and a relabelling of the programs' registers (expanding the transformed expressions in sympy and
compiling them again took seconds per set of coordinates on lalo).

Inputs. ``T`` (n, n) is a matrix of doubles (the exact rationals they are); ``Tinv`` the exact rational inverse
(sympy Rationals). The composed programs take the inputs (z, a) in the original layout (states first).

Bounds, each stated once here:

* The states s = T^-1 z become registers ``s_i = sum_j Tinv_ij z_j``: one ``scale`` op per non-zero entry by
  the tightest double interval around the exact rational (``_enclosed``) and one ``add``; ops of the program
  kernels, sound by induction over the registers (docs/soundness.md §5).
* Linear head of f: output l is ``L_l . (s, a) + c_l + rest_l`` with ``L`` and ``c`` enclosed as
  ``L_m +- L_r``, ``c_m +- c_r``. The head of z' is ``T L diag(T^-1, I)`` and ``T c``: every entry is the set
  {sum of exact rationals times points of the enclosures}, computed exactly in rationals as an interval
  (``_interval_products``) and enclosed outward by doubles, ``mid +- rad`` with ``rad`` rounded up.
* Rest of z': ``sum_l T_kl rest_l`` (``scale`` by the double T_kl, which is exact, and ``add``).
* Jacobian: ``dz'_k / dz_j = sum_{l,i} T_kl (df_l/ds_i)(s, a) Tinv_ij`` and ``dz'_k / da_j = sum_l T_kl
  (df_l/da_j)``. Each derivative of the compiled Jacobian is split once per model into its affine part
  ``lin_e . (s, a) + const_e`` (enclosed ``mid +- rad``) and the rest (``_jacobian_heads``). The affine parts
  are combined over (l, i) in exact rationals, with s = T^-1 z substituted, into exact rational intervals of
  coefficients of (z, a) and of the constant, each enclosed outward (a ``scale`` per input and one ``addc``):
  the enclosure of the affine function of (z, a) itself, with no interval taken over the hull of T^-1 [z]
  (which loses the cancellations: 2-5x wider boxes on lalo). Every nonlinear register gets one exact
  coefficient, summed over the (l, i) where it occurs (one ``scale``). The constant derivatives (enclosed in
  ``const_jac_lo/hi``) are summed with their coefficients as one exact rational interval. The kernel writes
  each output entry over the constant one, so an entry is either a program output or a constant, never both.
"""

from __future__ import annotations

from fractions import Fraction
from functools import lru_cache
from typing import Sequence

import numpy as np

from velm.errors import ReachError
from velm.interval import Interval
from velm.rounding import enclose_rational
from velm.reach.compiled import CompiledModel
from velm.reach.program import Op, Program, compile_program

__all__ = ["change_coordinates"]

_ZERO = (Fraction(0), Fraction(0))


def _enclosed(lo: Fraction, hi: Fraction) -> Interval:
    """The tightest double interval around the rational interval [lo, hi]."""
    return Interval(enclose_rational(lo)[0], enclose_rational(hi)[1])


def _mid_rad(iv: Interval) -> tuple[float, float]:
    """The (mid, rad) form the Taylor-model kernels read: ``mid +- rad`` contains the interval."""
    lo, hi = float(iv.lo), float(iv.hi)
    if lo == hi:
        return lo, 0.0
    return float(iv.mid), float(iv.rad)


def _interval_of(mid: float, rad: float) -> tuple[Fraction, Fraction]:
    """The exact rational interval [mid - rad, mid + rad] of a double enclosure."""
    m, r = Fraction(mid), Fraction(rad)
    return m - r, m + r


def _times(c: Fraction, iv: tuple[Fraction, Fraction]) -> tuple[Fraction, Fraction]:
    a, b = c * iv[0], c * iv[1]
    return (a, b) if a <= b else (b, a)


def _interval_products(left: Sequence[Sequence[Fraction]], right: Sequence[Sequence[tuple[Fraction, Fraction]]]
                       ) -> list[list[tuple[Fraction, Fraction]]]:
    """Exact rational matrix (p, q) times a matrix of rational intervals (q, r): the interval of every entry."""
    p, q, r = len(left), len(right), len(right[0]) if right else 0
    out = []
    for k in range(p):
        row = []
        for j in range(r):
            lo = hi = Fraction(0)
            for l in range(q):
                c = left[k][l]
                if c == 0:
                    continue
                a, b = _times(c, right[l][j])
                lo += a
                hi += b
            row.append((lo, hi))
        out.append(row)
    return out


def _over_z(row: Sequence[tuple[Fraction, Fraction]], Ti) -> list[tuple[Fraction, Fraction]]:
    """Interval coefficients of an affine form over (s, a) as coefficients over (z, a), s = T^-1 z: the state
    part times T^-1 (exact rational interval sums), the action part as it is."""
    n = len(Ti)
    out = []
    for q in range(n):
        lo = hi = Fraction(0)
        for p in range(n):
            if Ti[p][q] != 0:
                x, y = _times(Ti[p][q], row[p])
                lo += x
                hi += y
        out.append((lo, hi))
    return out + list(row[n:])


class _Builder:
    """The ops of a composed program: inputs (z, a), the s registers, then relabelled ops."""

    def __init__(self, n: int, m: int, Tinv: list[list[Fraction]]):
        self.ops: list[Op] = [Op("in", n=i) for i in range(n + m)]
        self.n, self.m = n, m
        self.Tinv = Tinv
        self._s: list[int] | None = None

    def emit(self, op: Op) -> int:
        if op.iv is not None:
            op.mid, op.rad = _mid_rad(op.iv)
        self.ops.append(op)
        return len(self.ops) - 1

    def scaled_sum(self, terms: list[tuple[int, Interval | None]]) -> int:
        """Register of sum_t c_t x_t (c None: 1)."""
        regs = [r if c is None else self.emit(Op("scale", (r,), iv=c)) for r, c in terms]
        return regs[0] if len(regs) == 1 else self.emit(Op("add", tuple(regs)))

    def states(self) -> list[int]:
        """Registers of s = T^-1 z (built on first use)."""
        if self._s is None:
            self._s = []
            for i in range(self.n):
                terms = [(j, None if q == 1 else _enclosed(q, q)) for j, q in enumerate(self.Tinv[i]) if q != 0]
                self._s.append(self.scaled_sum(terms))
        return self._s

    def relabel(self, prog: Program) -> list[int]:
        """Copy ``prog``'s ops after its inputs, its state inputs read from the s registers; returns the new
        register of each of ``prog``'s registers."""
        n, m = self.n, self.m
        uses_states = any(a < n for op in prog.ops[n + m:] for a in op.args)
        where = (self.states() if uses_states else list(range(n))) + list(range(n, n + m))
        for op in prog.ops[n + m:]:
            where.append(self.emit(Op(op.code, tuple(where[a] for a in op.args), n=op.n, iv=op.iv)))
        return where


def change_coordinates(cm: CompiledModel, symbols: Sequence, T: np.ndarray, Tinv: Sequence[Sequence]
                       ) -> CompiledModel:
    """``cm`` (f compiled over ``symbols`` = (s, a)) as the compiled model of z' = T f(T^-1 z, a) over (z, a)
    (module docstring). ``T`` doubles (exact), ``Tinv`` its exact rational inverse (sympy Rationals or
    Fractions)."""
    n, m = cm.n, cm.m
    if cm.jac is not None and len(cm.jac.exprs) != len(cm.jac.outputs):
        raise ReachError("change_coordinates needs a model compiled from its expressions (compile_model of a "
                         "SymbolicModel), not an already composed one: compose the coordinate changes first")
    T = np.asarray(T, dtype=float)
    if T.shape != (n, n) or len(Tinv) != n or any(len(row) != n for row in Tinv):
        raise ReachError(f"T and its inverse must be {n} x {n} for a model with {n} states")
    Tq = [[Fraction(float(x)) for x in row] for row in T]
    Ti = [[Fraction(int(q.p), int(q.q)) if hasattr(q, "p") else Fraction(q) for q in row] for row in Tinv]
    return CompiledModel(n, m, _compose_f(cm.f, n, m, Tq, Ti), *_compose_jacobian(cm, tuple(symbols), Tq, Ti),
                         costly_jacobian=cm.costly_jacobian)


def _compose_f(f: Program, n: int, m: int, Tq, Ti) -> Program:
    L = [[_interval_of(f.lin_mid[l, j], f.lin_rad[l, j]) for j in range(n + m)] for l in range(n)]
    # the head over (z, a): T L diag(T^-1, I)
    head = _interval_products(Tq, [_over_z(row, Ti) for row in L])
    consts = _interval_products(Tq, [[_interval_of(f.const_mid[l], f.const_rad[l])] for l in range(n)])
    lin = [[_mid_rad(_enclosed(*e)) for e in row] for row in head]
    cst = [_mid_rad(_enclosed(*row[0])) for row in consts]
    b = _Builder(n, m, Ti)
    where = b.relabel(f)
    rest = []
    for k in range(n):
        terms = [(where[f.rest[l]], None if Tq[k][l] == 1 else Interval(float(Tq[k][l])))
                 for l in range(n) if f.rest[l] >= 0 and Tq[k][l] != 0]
        rest.append(b.scaled_sum(terms) if terms else -1)
    return Program(b.ops, [], n + m, [], np.array([[x for x, _ in row] for row in lin]).reshape(n, n + m),
                   np.array([[r for _, r in row] for row in lin]).reshape(n, n + m),
                   np.array([x for x, _ in cst]), np.array([r for _, r in cst]), rest)


@lru_cache(maxsize=32)
def _jacobian_heads(exprs: tuple, symbols: tuple) -> Program:
    """The derivatives of the Jacobian program as a ``linear_head`` program: each output's affine part apart
    (compiled once per model)."""
    return compile_program(list(exprs), list(symbols), linear_head=True)


def _compose_jacobian(cm: CompiledModel, symbols: tuple, Tq, Ti) -> tuple:
    n, m = cm.n, cm.m
    b = _Builder(n, m, Ti)
    # variable derivative e (entry (l, c)): lin_e . (s, a) + const_e + rest_e, with s = T^-1 z
    var: dict[tuple[int, int], int] = {}
    lin_z: list[list[tuple[Fraction, Fraction]]] = []     # per e: coefficients over (z, a)
    const_e: list[tuple[Fraction, Fraction]] = []
    rest_e: list[int] = []
    if cm.jac is not None:
        heads = _jacobian_heads(tuple(cm.jac.exprs), tuple(symbols))
        where = b.relabel(heads)
        for e, (l, c) in enumerate(cm.jac_entries):
            var[(l, c)] = e
            L = [_interval_of(heads.lin_mid[e, p], heads.lin_rad[e, p]) for p in range(n + m)]
            lin_z.append(_over_z(L, Ti))
            const_e.append(_interval_of(heads.const_mid[e], heads.const_rad[e]))
            rest_e.append(where[heads.rest[e]] if heads.rest[e] >= 0 else -1)
    const = [[(Fraction(float(cm.const_jac_lo[l, c])), Fraction(float(cm.const_jac_hi[l, c])))
              for c in range(n + m)] for l in range(n)]

    def coefficient(k: int, l: int, c: int, j: int) -> Fraction:
        """The coefficient of df_l/d(s, a)_c in dz'_k/d(z, a)_j."""
        if j < n:
            return Tq[k][l] * Ti[c][j] if c < n else Fraction(0)
        return Tq[k][l] if c == j else Fraction(0)

    outputs, rows, cols = [], [], []
    clo = np.zeros((n, n + m))
    chi = np.zeros((n, n + m))
    for k in range(n):
        for j in range(n + m):
            lin = [_ZERO] * (n + m)
            rest: dict[int, Fraction] = {}
            lo = hi = Fraction(0)
            for l in range(n):
                if Tq[k][l] == 0:
                    continue
                for c in range(n + m):
                    q = coefficient(k, l, c, j)
                    if q == 0:
                        continue
                    e = var.get((l, c))
                    if e is None:
                        x, y = _times(q, const[l][c])
                        lo, hi = lo + x, hi + y
                        continue
                    lin = [(u + x, v + y) for (u, v), (x, y) in zip(lin, (_times(q, iv) for iv in lin_z[e]))]
                    x, y = _times(q, const_e[e])
                    lo, hi = lo + x, hi + y
                    if rest_e[e] >= 0:
                        rest[rest_e[e]] = rest.get(rest_e[e], Fraction(0)) + q
            terms = [(p, _enclosed(*iv)) for p, iv in enumerate(lin) if iv != _ZERO]
            terms += [(r, _enclosed(q, q)) for r, q in rest.items() if q != 0]
            if terms:
                reg = b.scaled_sum(terms)
                if lo != 0 or hi != 0:
                    reg = b.emit(Op("addc", (reg,), iv=_enclosed(lo, hi)))
                outputs.append(reg)
                rows.append(k)
                cols.append(j)
            elif lo != 0 or hi != 0:
                iv = _enclosed(lo, hi)
                clo[k, j], chi[k, j] = float(iv.lo), float(iv.hi)
    jac = Program(b.ops, outputs, n + m, []) if outputs else None
    return jac, np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64), clo, chi
