"""One atom of a safety formula in normal form: ``g(s) <= 0`` (or ``g(s) < 0`` when strict)."""

from __future__ import annotations

from fractions import Fraction
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike
import sympy

from velm.expr import expr_to_text
from velm.spec._compile import compile_linear, compile_poly
from velm.spec._sides import as_fraction

__all__ = ["Atom", "format_number"]


def format_number(r: sympy.Rational | Fraction) -> str:
    """Exact text of a rational: a decimal when it terminates (0.4, -3.3, 1e-06 style avoided), else p/q."""
    f = Fraction(int(r.numerator), int(r.denominator))
    if f.denominator == 1:
        return str(f.numerator)
    q = f.denominator
    twos = fives = 0
    while q % 2 == 0:
        q //= 2
        twos += 1
    while q % 5 == 0:
        q //= 5
        fives += 1
    if q != 1:
        return f"{f.numerator}/{f.denominator}"
    digits = max(twos, fives)
    scaled = abs(f.numerator) * (10**digits // f.denominator)
    whole, frac = divmod(scaled, 10**digits)
    sign = "-" if f < 0 else ""
    return f"{sign}{whole}.{str(frac).rjust(digits, '0')}"


class Atom:
    """``g(s) <= 0`` (``< 0`` when :attr:`strict`), with g a polynomial over the state symbols.

    Attributes: ``expr`` (sympy g over :func:`velm.expr.symbol` of the names), ``strict``, ``linear``,
    ``coeffs`` / ``const`` (float64, nearest doubles, g = coeffs·s + const; None unless linear),
    ``coeffs_exact`` / ``const_exact`` (sympy Rationals, the exact decimal semantics; None unless linear),
    ``text_pos`` (index of the comparison in the formula text).
    """

    __slots__ = (
        "expr", "strict", "linear", "coeffs", "const", "coeffs_exact", "const_exact", "text_pos",
        "names", "_point", "_upper",
    )

    def __init__(self, g: sympy.Expr, strict: bool, names: Sequence[str], symbols: Sequence[sympy.Symbol], text_pos: int):
        self.strict = bool(strict)
        self.text_pos = int(text_pos)
        self.names = tuple(names)
        poly = sympy.Poly(g, *symbols)
        if poly.total_degree() <= 1:
            cs = [sympy.Rational(poly.coeff_monomial(s)) for s in symbols]
            k = sympy.Rational(poly.coeff_monomial(1))
            self.linear = True
            self.coeffs_exact = tuple(cs)
            self.const_exact = k
            self.expr = sympy.Add(*[c * s for c, s in zip(cs, symbols)], k)
            point, upper = compile_linear([as_fraction(c) for c in cs], as_fraction(k))
            coeffs = np.array([float(as_fraction(c)) for c in cs], dtype=float)
            coeffs.setflags(write=False)
            self.coeffs = coeffs
            self.const = float(as_fraction(k))
            self._point, self._upper = point, upper
        else:
            self.linear = False
            self.coeffs = self.const = self.coeffs_exact = self.const_exact = None
            self.expr = g
            point, box = compile_poly(g, {s: i for i, s in enumerate(symbols)})
            self._point = lambda S: np.broadcast_to(point(S), S.shape[:-1])

            def upper(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
                return np.broadcast_to(box(lo, hi)[1], np.broadcast_shapes(lo.shape, hi.shape)[:-1])

            self._upper = upper

    def value(self, states: ArrayLike) -> np.ndarray:
        """g at each state (double arithmetic), shape ``states.shape[:-1]``."""
        with np.errstate(all="ignore"):
            return self._point(np.asarray(states, dtype=float))

    def upper(self, lo: ArrayLike, hi: ArrayLike) -> np.ndarray:
        """A sound upper bound of g over the box [lo, hi] (of the exact g and of :meth:`value`)."""
        with np.errstate(all="ignore"):
            return self._upper(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))

    def __str__(self) -> str:
        op = "<" if self.strict else "<="
        if self.linear:
            terms = [(c, n) for c, n in zip(self.coeffs_exact, self.names) if c != 0]
            rhs = -self.const_exact
            if len(terms) == 1 and terms[0][0] < 0:  # -2*x + 1 <= 0  ->  2*x >= 1
                c, n = terms[0]
                return f"{_term(-c, n, first=True)} {'>' if self.strict else '>='} {format_number(-rhs)}"
            if not terms:
                return f"0 {op} {format_number(rhs)}"
            lhs = " ".join(_term(c, n, first=i == 0) for i, (c, n) in enumerate(terms))
            return f"{lhs} {op} {format_number(rhs)}"
        k, rest = self.expr.as_coeff_Add()
        return f"{expr_to_text(rest)} {op} {format_number(-k)}"

    def __repr__(self) -> str:
        return f"Atom({str(self)!r})"

    def __reduce__(self):  # rebuilt (and recompiled) from g
        from velm.expr import symbol

        return (Atom, (self.expr, self.strict, self.names, [symbol(n) for n in self.names], self.text_pos))


def _term(c: sympy.Rational, name: str, first: bool) -> str:
    mag = abs(c)
    body = name if mag == 1 else f"{format_number(mag)}*{name}"
    if first:
        return f"-{body}" if c < 0 else body
    return f"- {body}" if c < 0 else f"+ {body}"
