"""Convert one side of a comparison (an arithmetic AST of :mod:`velm.expr`) into a polynomial plus abs terms.

A side is ``rest + sum_j c_j * abs(e_j)`` with ``rest`` and every ``e_j`` polynomials over the state
symbols with exact rational coefficients and ``c_j`` rational constants. Anything else (other functions,
division by a state expression, non-integer powers, abs inside a product, power or another abs) is a
:class:`~velm.errors.SpecError` at the offending position.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Mapping

import sympy

from velm import expr as E
from velm.errors import SpecError

#: the largest integer exponent accepted in a formula
MAX_POWER = 64

_POLY_HELP = (
    "atoms must be polynomial in the state variables: use numbers, state names, + - *, "
    "/ by a constant, ** with a non-negative integer constant exponent, and abs()"
)


def leftmost(node: E.Node) -> int:
    """Position of the first character of ``node`` in the text (parentheses aside)."""
    pos = node.pos
    for child in _children(node):
        pos = min(pos, leftmost(child))
    return pos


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

    @property
    def is_constant(self) -> bool:
        return not self.abs_terms and not self.rest.free_symbols

    @property
    def has_symbols(self) -> bool:
        return bool(self.rest.free_symbols) or bool(self.abs_terms)

    def scale(self, c: sympy.Rational) -> "Side":
        if c == 0:
            return Side(sympy.Integer(0))
        return Side(c * self.rest, tuple((c * k, e, p) for k, e, p in self.abs_terms))

    def plus(self, other: "Side") -> "Side":
        return Side(self.rest + other.rest, _merge(self.abs_terms + other.abs_terms))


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

    def conv(n: E.Node) -> Side:
        if isinstance(n, E.Num):
            return Side(sympy.Rational(n.value.numerator, n.value.denominator))
        if isinstance(n, E.Name):
            if n.id in symbols:
                return Side(symbols[n.id])
            known = ", ".join(symbols)
            if n.id in {"pi", "E"}:
                raise fail(f"named constant {n.id!r} is not allowed in a safety formula: write its decimal value", n.pos)
            raise fail(f"unknown name {n.id!r} (the state variables are: {known})", n.pos)
        if isinstance(n, E.Neg):
            return conv(n.operand).scale(sympy.Integer(-1))
        if isinstance(n, E.BinOp):
            a = conv(n.left)
            b = conv(n.right)
            if n.op == "+":
                return a.plus(b)
            if n.op == "-":
                return a.plus(b.scale(sympy.Integer(-1)))
            if n.op == "*":
                if a.is_constant:
                    return b.scale(a.rest)
                if b.is_constant:
                    return a.scale(b.rest)
                no_abs(a, "inside a product of state expressions")
                no_abs(b, "inside a product of state expressions")
                return Side(a.rest * b.rest)
            if n.op == "/":
                if not b.is_constant:
                    raise fail(f"division by an expression of the state is not polynomial; {_POLY_HELP}", n.pos)
                if b.rest == 0:
                    raise fail("division by zero", n.pos)
                return a.scale(1 / b.rest)
            # '**'
            if not b.is_constant:
                raise fail(f"the exponent must be a constant non-negative integer; {_POLY_HELP}", n.pos)
            k = b.rest
            if not k.is_Integer or k < 0:
                raise fail(f"the exponent must be a non-negative integer, got {k}; {_POLY_HELP}", n.pos)
            if k > MAX_POWER:
                raise fail(f"the exponent {k} is too large (at most {MAX_POWER})", n.pos)
            no_abs(a, "inside a power (write x**2 instead of abs(x)**2)")
            return Side(a.rest ** int(k))
        if isinstance(n, E.Call):
            if n.fn not in {"abs", "Abs"}:
                raise fail(f"function {n.fn!r} is not allowed in a safety formula (the only function is abs); {_POLY_HELP}", n.pos)
            if len(n.args) != 1:
                raise fail(f"abs() takes 1 argument, got {len(n.args)}", n.pos)
            arg = conv(n.args[0])
            no_abs(arg, "inside another abs()")
            if arg.is_constant:
                return Side(abs(arg.rest))
            return Side(sympy.Integer(0), ((sympy.Integer(1), _normalise_abs_arg(arg.rest), n.pos),))
        what = "a comparison" if isinstance(n, E.Compare) else f"'{'not' if isinstance(n, E.Not) else n.op}'"
        raise fail(f"{what} cannot be used inside arithmetic; combine comparisons with and/or/not", leftmost(n))

    return conv(node)


def as_fraction(r: sympy.Rational) -> Fraction:
    return Fraction(int(r.p), int(r.q))
