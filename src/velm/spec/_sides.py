"""Convert one side of a comparison (an arithmetic AST of :mod:`velm.expr`) into a polynomial plus abs terms.

A side is ``rest + sum_j c_j * abs(e_j)`` with ``rest`` and every ``e_j`` polynomials over the state
symbols with exact rational coefficients and ``c_j`` rational constants. Anything else (other functions,
division by a state expression, non-integer powers, abs inside a product, power or another abs) is a
:class:`~velm.errors.SpecError` at the offending position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Mapping

import sympy

from velm import expr as E
from velm.errors import SpecError

#: the largest integer exponent accepted in a formula, and the largest degree of a comparison's polynomial
MAX_POWER = 64
#: the most monomials a comparison side may expand into (an upper bound counted before expanding)
MAX_TERMS = 10_000

_POLY_HELP = (
    "atoms must be polynomial in the state variables: use numbers, state names, + - *, "
    "/ by a constant, ** with a non-negative integer constant exponent, and abs()"
)


def leftmost(node: E.Node) -> int:
    """Position of the first character of ``node`` in the text (parentheses aside).

    Only a chain's first operand, a comparison's first side and a connective's first item can start before
    the node's own position (a sign, a call's name and 'not' come first), so this follows them in a loop.
    """
    while True:
        if isinstance(node, E.BinOp):
            node = node.left
        elif isinstance(node, E.Compare):
            node = node.operands[0]
        elif isinstance(node, E.BoolOp):
            node = node.items[0]
        else:
            return node.pos


def _children(node: E.Node) -> tuple[E.Node, ...]:
    if isinstance(node, E.BinOp):
        return (node.left, node.right)
    if isinstance(node, (E.Neg, E.Not)):
        return (node.operand,)
    if isinstance(node, E.Call):
        return node.args
    if isinstance(node, E.Compare):
        return node.operands
    if isinstance(node, E.BoolOp):
        return node.items
    return ()


@dataclass(frozen=True)
class Side:
    rest: sympy.Expr
    abs_terms: tuple[tuple[sympy.Rational, sympy.Expr, int], ...] = ()  # (coefficient, argument, text position)
    degree: int = 0  # an upper bound of the polynomial degree
    size: int = 1  # an upper bound of the number of monomials once expanded

    @property
    def is_constant(self) -> bool:
        return not self.abs_terms and not self.rest.free_symbols

    @property
    def has_symbols(self) -> bool:
        return bool(self.rest.free_symbols) or bool(self.abs_terms)

    def scale(self, c: sympy.Rational) -> "Side":
        if c == 0:
            return Side(sympy.Integer(0))
        return Side(c * self.rest, tuple((c * k, e, p) for k, e, p in self.abs_terms), self.degree, self.size)

    def plus(self, other: "Side") -> "Side":
        return Side.total([self, other])

    @staticmethod
    def total(sides: "list[Side]") -> "Side":
        """The sum of many sides at once (one sympy Add, not a chain of them)."""
        return Side(
            sympy.Add(*[x.rest for x in sides]),
            _merge(tuple(t for x in sides for t in x.abs_terms)),
            max(x.degree for x in sides),
            sum(x.size for x in sides),
        )


def _merge(terms: tuple[tuple[sympy.Rational, sympy.Expr, int], ...]) -> tuple[tuple[sympy.Rational, sympy.Expr, int], ...]:
    """Add the coefficients of equal abs arguments (|-e| = |e|) and drop the ones that cancel."""
    out: dict[sympy.Expr, list] = {}
    for c, e, p in terms:
        if e in out:
            out[e][0] += c
        else:
            out[e] = [c, p]
    return tuple((c, e, p) for e, (c, p) in out.items() if c != 0)


def _normalise_abs_arg(e: sympy.Expr) -> sympy.Expr:
    e = sympy.expand(e)
    return -e if e.could_extract_minus_sign() else e


def convert(node: E.Node, symbols: Mapping[str, sympy.Symbol], text: str) -> Side:
    """Convert an arithmetic AST node to a :class:`Side`, or raise a SpecError pointing into ``text``."""

    def fail(message: str, pos: int) -> SpecError:
        return SpecError(message, text, pos)

    def no_abs(side: Side, where: str) -> None:
        if side.abs_terms:
            raise fail(
                f"abs() cannot be used {where}: it may only be a term of a comparison side, as in "
                "'abs(x - 1) <= 0.5' or 'abs(x) + abs(y) <= 2'",
                side.abs_terms[0][2],
            )

    def bounded(side: Side, pos: int) -> Side:
        if side.degree > MAX_POWER:
            raise fail(f"the polynomial degree is too large (more than {MAX_POWER})", pos)
        if side.size > MAX_TERMS:
            raise fail(f"this expands into too many terms (more than {MAX_TERMS})", pos)
        return side

    def times(a: Side, b: Side, pos: int) -> Side:
        if a.is_constant:
            return b.scale(a.rest)
        if b.is_constant:
            return a.scale(b.rest)
        no_abs(a, "inside a product of state expressions")
        no_abs(b, "inside a product of state expressions")
        return bounded(Side(a.rest * b.rest, (), a.degree + b.degree, a.size * b.size), pos)

    def conv(n: E.Node) -> Side:
        if isinstance(n, E.Num):
            return Side(sympy.Rational(n.value.numerator, n.value.denominator))
        if isinstance(n, E.Name):
            if n.id in symbols:
                return Side(symbols[n.id], (), 1, 1)
            known = ", ".join(symbols)
            if n.id in {"pi", "E"}:
                raise fail(f"named constant {n.id!r} is not allowed in a safety formula: write its decimal value", n.pos)
            raise fail(f"unknown name {n.id!r} (the state variables are: {known})", n.pos)
        if isinstance(n, E.Neg):
            return conv(n.operand).scale(sympy.Integer(-1))
        if isinstance(n, E.BinOp) and n.op in ("+", "-"):
            first, spine = E.chain(n, {"+", "-"})
            sides = [conv(first)]
            for b in spine:
                right = conv(b.right)
                sides.append(right if b.op == "+" else right.scale(sympy.Integer(-1)))
            return bounded(Side.total(sides), n.pos)
        if isinstance(n, E.BinOp) and n.op in ("*", "/"):
            first, spine = E.chain(n, {"*", "/"})
            acc = conv(first)
            for b in spine:
                right = conv(b.right)
                if b.op == "*":
                    acc = times(acc, right, b.pos)
                    continue
                if not right.is_constant:
                    raise fail(f"division by an expression of the state is not polynomial; {_POLY_HELP}", b.pos)
                if right.rest == 0:
                    raise fail("division by zero", b.pos)
                acc = acc.scale(1 / right.rest)
            return acc
        if isinstance(n, E.BinOp):  # '**'
            a = conv(n.left)
            b = conv(n.right)
            if not b.is_constant:
                raise fail(f"the exponent must be a constant non-negative integer; {_POLY_HELP}", n.pos)
            k = b.rest
            if not k.is_Integer or k < 0:
                raise fail(f"the exponent must be a non-negative integer, got {k}; {_POLY_HELP}", n.pos)
            if k > MAX_POWER:
                raise fail(f"the exponent {k} is too large (at most {MAX_POWER})", n.pos)
            no_abs(a, "inside a power (write x**2 instead of abs(x)**2)")
            k = int(k)
            if a.is_constant:
                return Side(E._power(a.rest, sympy.Integer(k), lambda m: fail(m, n.pos)))
            return bounded(Side(a.rest**k, (), a.degree * k, _monomials(a.size, k)), n.pos)
        if isinstance(n, E.Call):
            if n.fn not in {"abs", "Abs"}:
                raise fail(f"function {n.fn!r} is not allowed in a safety formula (the only function is abs); {_POLY_HELP}", n.pos)
            if len(n.args) != 1:
                raise fail(f"abs() takes 1 argument, got {len(n.args)}", n.pos)
            arg = conv(n.args[0])
            no_abs(arg, "inside another abs()")
            if arg.is_constant:
                return Side(abs(arg.rest))
            term = (sympy.Integer(1), _normalise_abs_arg(arg.rest), n.pos)
            return Side(sympy.Integer(0), (term,), arg.degree, arg.size)
        what = "a comparison" if isinstance(n, E.Compare) else f"'{'not' if isinstance(n, E.Not) else n.op}'"
        raise fail(f"{what} cannot be used inside arithmetic; combine comparisons with and/or/not", leftmost(n))

    return conv(node)


def _monomials(size: int, k: int) -> int:
    """An upper bound of the monomials of (a sum of ``size`` monomials) ** k: the multisets of k of them."""
    return math.comb(size + k - 1, k) if size > 1 else 1


def as_fraction(r: sympy.Rational) -> Fraction:
    return Fraction(int(r.p), int(r.q))
