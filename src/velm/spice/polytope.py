"""SPICE's safe and unsafe regions as unions of convex polytopes ``{s : P s + q <= 0}``, derived from a card's
own safety formula (:class:`velm.spec.Spec`).

* a linear atom ``a.s + b <= 0`` (or ``< 0``) is one half-space row; a strict atom becomes the closed
  half-space (they differ on the boundary only, a set of measure zero);
* a conjunction intersects its parts' polytopes, a disjunction is the union of them (the formula is expanded
  into disjunctive normal form);
* a quadratic atom ``sum_i a_i (x_i - c_i)^2 <= R`` without cross terms (a_i > 0, an axis-aligned ellipse or
  disc, e.g. road_2d's ``x**2 + y**2 <= 100``) is replaced by an *inner* polytope: in one variable the exact
  interval, in two the inscribed regular polygon with ``sides`` sides (vertices on the ellipse), in three or
  more the inscribed box. Any other nonlinear atom is refused.

So the safe polytopes are exact for a linear formula and inside the safe set otherwise. The unsafe polytopes
cover the complement of the safe polytopes (the negation in disjunctive normal form).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import sympy

from velm.errors import SpecError

__all__ = ["Polytope", "safe_polytopes", "unsafe_polytopes", "MAX_POLYTOPES"]

#: disjunctive normal forms larger than this are refused (the shield solves one QP per polytope)
MAX_POLYTOPES = 4096


@dataclass(frozen=True)
class Polytope:
    """``{s : P s + q <= 0}`` (rows of P: outward normals)."""

    P: np.ndarray
    q: np.ndarray

    def contains(self, states, tol: float = 0.0) -> np.ndarray:
        """Whether each state (..., n) lies in the polytope (within ``tol``)."""
        S = np.asarray(states, float)
        return np.all(S @ self.P.T + self.q <= tol, axis=-1)

    def violation(self, s) -> float:
        """The largest row value at ``s`` (<= 0 inside)."""
        return float(np.max(self.P @ np.asarray(s, float) + self.q))


def _rows_of_atom(atom, n: int, sides: int) -> list[tuple[np.ndarray, float]]:
    """The half-space rows (a, b) of ``a.s + b <= 0`` that describe the atom (an inner polytope if quadratic)."""
    if atom.linear:
        return [(np.array(atom.coeffs, float), float(atom.const))]
    from velm.expr import symbol

    syms = [symbol(name) for name in atom.names]
    poly = sympy.Poly(atom.expr, *syms)
    used = [i for i, s in enumerate(syms) if poly.degree(s) > 0]
    ok = poly.total_degree() == 2 and all(
        sum(mon) <= 1 or (max(mon) == 2) for mon in poly.monoms())
    sq = {i: float(poly.coeff_monomial(syms[i] ** 2)) for i in used}
    if not ok or any(sq[i] <= 0 for i in used):
        raise SpecError(f"SPICE needs linear atoms or an axis-aligned ellipse sum a_i (x_i - c_i)^2 <= R; the atom "
                        f"{atom} is neither (rewrite the safety formula with linear atoms)")
    lin = {i: float(poly.coeff_monomial(syms[i])) for i in used}
    centre = {i: -lin[i] / (2 * sq[i]) for i in used}
    radius2 = sum(sq[i] * centre[i] ** 2 for i in used) - float(poly.coeff_monomial(1))
    if radius2 <= 0:
        raise SpecError(f"the atom {atom} holds on at most one point: SPICE has no polytope inside it")
    r = float(np.sqrt(radius2))
    k = len(used)
    if k == 1:
        normals, offset = [np.array([1.0]), np.array([-1.0])], r
    elif k == 2:
        ang = (2 * np.arange(sides) + 1) * np.pi / sides
        normals, offset = list(np.stack([np.cos(ang), np.sin(ang)], 1)), r * np.cos(np.pi / sides)
    else:
        normals = [sign * np.eye(k)[d] for d in range(k) for sign in (1.0, -1.0)]
        offset = r / np.sqrt(k)
    rows = []
    for u in normals:   # u . (sqrt(a) (x - c)) <= offset, in the state's coordinates
        a = np.zeros(n)
        for t, i in enumerate(used):
            a[i] = u[t] * np.sqrt(sq[i])
        rows.append((a, -offset - float(sum(a[i] * centre[i] for i in used))))
    return rows


def _dnf(tree) -> list[list[int]]:
    if tree[0] == "atom":
        return [[tree[1]]]
    parts = [_dnf(t) for t in tree[1]]
    if tree[0] == "or":
        return [c for p in parts for c in p]
    out = [[]]
    for p in parts:
        out = [a + b for a in out for b in p]
        if len(out) > MAX_POLYTOPES:
            raise SpecError(f"the safety formula expands to more than {MAX_POLYTOPES} polytopes")
    return out


def safe_polytopes(spec, sides: int = 16) -> list[Polytope]:
    """The safe polytopes of ``spec`` (see the module docstring): their union is the safe set for a linear
    formula, and inside it otherwise."""
    n = spec.n
    rows_of = [_rows_of_atom(a, n, sides) for a in spec.atoms]
    out = []
    for conj in _dnf(spec.tree):
        rows = [r for i in conj for r in rows_of[i]]
        out.append(Polytope(np.array([a for a, _ in rows]).reshape(-1, n), np.array([b for _, b in rows])))
    return out


def unsafe_polytopes(safe: list[Polytope]) -> list[Polytope]:
    """Polytopes whose union is the complement of the union of ``safe`` (the closure of it: boundary shared):
    one row of each safe polytope is violated, for every combination of rows."""
    if not safe:
        raise SpecError("no safe polytope: the safe set is empty")
    count = int(np.prod([len(p.q) for p in safe], dtype=float))
    if count > MAX_POLYTOPES:
        raise SpecError(f"the unsafe set expands to {count} polytopes (more than {MAX_POLYTOPES})")
    out = []
    for choice in itertools.product(*(range(len(p.q)) for p in safe)):
        P = np.array([-p.P[k] for p, k in zip(safe, choice)])
        q = np.array([-p.q[k] for p, k in zip(safe, choice)])
        out.append(Polytope(P, q))
    return out
