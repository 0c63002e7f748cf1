"""A small, safe parser for the expression language of cards and formulas.

User text (benchmark cards, safety formulas, learned-model JSON) is never passed to ``eval`` or to
``sympy.parse_expr``. It is tokenised and parsed here by recursive descent into a tiny AST that records
the position of every node, so that errors can point at the offending character. Arithmetic sub-trees
are converted to sympy with decimal literals kept *exact* (``0.1`` becomes ``Rational(1, 10)``): the
reachability engine encloses each constant soundly instead of trusting the nearest double.

Grammar (lowest precedence first)::

    or_expr    := and_expr ('or' and_expr)*
    and_expr   := not_expr ('and' not_expr)*
    not_expr   := 'not' not_expr | comparison
    comparison := arith (('<=' | '<' | '>=' | '>' | '==') arith)*
    arith      := term (('+' | '-') term)*
    term       := unary (('*' | '/') unary)*
    unary      := ('-' | '+') unary | power
    power      := primary ('**' unary)?
    primary    := NUMBER | NAME | NAME '(' args ')' | '(' or_expr ')'
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from fractions import Fraction
from typing import Callable, Iterable, Mapping, Sequence

import sympy

from velm.errors import ExpressionError, SpecError

__all__ = [
    "Node",
    "Num",
    "Name",
    "Call",
    "BinOp",
    "Neg",
    "Compare",
    "BoolOp",
    "Not",
    "parse",
    "parse_arith",
    "to_sympy",
    "FUNCTIONS",
    "check_names",
    "symbol",
    "expr_to_text",
]

#: Functions allowed in expressions and their sympy counterparts (``where`` is handled specially).
FUNCTIONS: dict[str, Callable[..., sympy.Expr]] = {
    "sin": sympy.sin,
    "cos": sympy.cos,
    "tan": sympy.tan,
    "exp": sympy.exp,
    "log": sympy.log,
    "sqrt": sympy.sqrt,
    "abs": sympy.Abs,
    "tanh": sympy.tanh,
    "min": sympy.Min,
    "max": sympy.Max,
    # the names sympy prints, so that printed expressions parse back
    "Abs": sympy.Abs,
    "Min": sympy.Min,
    "Max": sympy.Max,
}
_ARITY = {"Abs": 1, "sin": 1, "cos": 1, "tan": 1, "exp": 1, "log": 1, "sqrt": 1, "abs": 1, "tanh": 1, "where": 3}
_CONSTANTS = {"pi": sympy.pi, "E": sympy.E}
_KEYWORDS = {"and", "or", "not"}

_TOKEN = re.compile(
    r"""
    (?P<ws>\s+)
  | (?P<num>(?:\d+\.\d*|\.\d+|\d+)(?:[eE][+-]?\d+)?)
  | (?P<name>[A-Za-z_][A-Za-z_0-9]*)
  | (?P<op>\*\*|<=|>=|==|!=|[-+*/(),<>^&|!=])
    """,
    re.VERBOSE,
)


# ----------------------------------------------------------------------------------------------- AST
@dataclass(frozen=True)
class Node:
    pos: int


@dataclass(frozen=True)
class Num(Node):
    value: Fraction
    text: str


@dataclass(frozen=True)
class Name(Node):
    id: str


@dataclass(frozen=True)
class Call(Node):
    fn: str
    args: tuple[Node, ...]


@dataclass(frozen=True)
class BinOp(Node):
    op: str  # one of + - * / **
    left: Node
    right: Node


@dataclass(frozen=True)
class Neg(Node):
    operand: Node


@dataclass(frozen=True)
class Compare(Node):
    ops: tuple[str, ...]
    operands: tuple[Node, ...]


@dataclass(frozen=True)
class BoolOp(Node):
    op: str  # 'and' | 'or'
    items: tuple[Node, ...]


@dataclass(frozen=True)
class Not(Node):
    operand: Node


# ------------------------------------------------------------------------------------------- tokens
@dataclass
class _Tok:
    kind: str  # num | name | op | kw | end
    text: str
    pos: int


def _tokenise(text: str, error: Callable[[str, int], Exception]) -> list[_Tok]:
    toks: list[_Tok] = []
    i = 0
    while i < len(text):
        m = _TOKEN.match(text, i)
        if m is None:
            raise error(f"unexpected character {text[i]!r}", i)
        kind = m.lastgroup
        tok = m.group()
        if kind == "ws":
            pass
        elif kind == "op" and tok in {"^", "&", "|", "!", "=", "!="}:
            hint = {
                "^": "use '**' for powers",
                "&": "use 'and'",
                "|": "use 'or'",
                "!": "use 'not'",
                "=": "use '<=' or '>=' (or '==' inside a where() condition)",
                "!=": "write a band such as 'x <= a or x >= b'",
            }[tok]
            raise error(f"unsupported operator {tok!r}: {hint}", i)
        elif kind == "name" and tok in _KEYWORDS:
            toks.append(_Tok("kw", tok, i))
        else:
            toks.append(_Tok(kind, tok, i))  # type: ignore[arg-type]
        i = m.end()
    toks.append(_Tok("end", "", len(text)))
    return toks


class _Parser:
    def __init__(self, text: str, error: Callable[[str, int], Exception]):
        self.text = text
        self.error = error
        self.toks = _tokenise(text, error)
        self.i = 0

    # helpers
    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def take(self) -> _Tok:
        t = self.toks[self.i]
        self.i += 1
        return t

    def at(self, kind: str, text: str | None = None) -> bool:
        t = self.tok
        return t.kind == kind and (text is None or t.text == text)

    def expect(self, kind: str, text: str) -> _Tok:
        if not self.at(kind, text):
            found = "end of text" if self.tok.kind == "end" else repr(self.tok.text)
            raise self.error(f"expected {text!r}, found {found}", self.tok.pos)
        return self.take()

    # grammar
    def parse_all(self) -> Node:
        if self.tok.kind == "end":
            raise self.error("empty expression", 0)
        node = self.or_expr()
        if self.tok.kind != "end":
            raise self.error(f"unexpected {self.tok.text!r} after a complete expression", self.tok.pos)
        return node

    def or_expr(self) -> Node:
        first = self.and_expr()
        items = [first]
        while self.at("kw", "or"):
            self.take()
            items.append(self.and_expr())
        return first if len(items) == 1 else BoolOp(first.pos, "or", tuple(items))

    def and_expr(self) -> Node:
        first = self.not_expr()
        items = [first]
        while self.at("kw", "and"):
            self.take()
            items.append(self.not_expr())
        return first if len(items) == 1 else BoolOp(first.pos, "and", tuple(items))

    def not_expr(self) -> Node:
        if self.at("kw", "not"):
            t = self.take()
            return Not(t.pos, self.not_expr())
        return self.comparison()

    def comparison(self) -> Node:
        first = self.arith()
        ops: list[str] = []
        operands = [first]
        while self.tok.kind == "op" and self.tok.text in {"<=", "<", ">=", ">", "=="}:
            ops.append(self.take().text)
            operands.append(self.arith())
        if not ops:
            return first
        return Compare(first.pos, tuple(ops), tuple(operands))

    def arith(self) -> Node:
        node = self.term()
        while self.tok.kind == "op" and self.tok.text in {"+", "-"}:
            t = self.take()
            node = BinOp(t.pos, t.text, node, self.term())
        return node

    def term(self) -> Node:
        node = self.unary()
        while self.tok.kind == "op" and self.tok.text in {"*", "/"}:
            t = self.take()
            node = BinOp(t.pos, t.text, node, self.unary())
        return node

    def unary(self) -> Node:
        if self.tok.kind == "op" and self.tok.text in {"-", "+"}:
            t = self.take()
            operand = self.unary()
            return Neg(t.pos, operand) if t.text == "-" else operand
        return self.power()

    def power(self) -> Node:
        base = self.primary()
        if self.at("op", "**"):
            t = self.take()
            return BinOp(t.pos, "**", base, self.unary())
        return base

    def primary(self) -> Node:
        t = self.tok
        if t.kind == "num":
            self.take()
            return Num(t.pos, Fraction(t.text), t.text)
        if t.kind == "name":
            self.take()
            if self.at("op", "("):
                self.take()
                args: list[Node] = []
                if not self.at("op", ")"):
                    args.append(self.or_expr())
                    while self.at("op", ","):
                        self.take()
                        args.append(self.or_expr())
                self.expect("op", ")")
                return Call(t.pos, t.text, tuple(args))
            return Name(t.pos, t.text)
        if t.kind == "op" and t.text == "(":
            self.take()
            node = self.or_expr()
            self.expect("op", ")")
            return node
        if t.kind == "end":
            raise self.error("the expression ends too early", t.pos)
        raise self.error(f"unexpected {t.text!r}", t.pos)


def _expression_error(text: str) -> Callable[[str, int], Exception]:
    def make(message: str, pos: int) -> Exception:
        return ExpressionError(f"{message}\n  {text}\n  {' ' * pos}^")

    return make


def _spec_error(text: str) -> Callable[[str, int], Exception]:
    def make(message: str, pos: int) -> Exception:
        return SpecError(message, text, pos)

    return make


def parse(text: str, *, for_spec: bool = False) -> Node:
    """Parse ``text`` into an AST (comparisons and connectives allowed). Raises with a caret at the error."""
    if not isinstance(text, str):
        raise (SpecError if for_spec else ExpressionError)(f"expected a string, got {type(text).__name__}")
    error = _spec_error(text) if for_spec else _expression_error(text)
    return _Parser(text, error).parse_all()


def parse_arith(text: str, names: Iterable[str], *, extra_symbols: Mapping[str, sympy.Symbol] | None = None) -> sympy.Expr:
    """Parse an arithmetic expression over ``names`` into sympy, with exact rational constants.

    Comparisons are only allowed inside ``where(cond, a, b)``.
    """
    node = parse(text)
    symbols = {n: symbol(n) for n in names}
    if extra_symbols:
        symbols.update(extra_symbols)
    return to_sympy(node, symbols, text)


def _number(value: Fraction) -> sympy.Expr:
    return sympy.Rational(value.numerator, value.denominator)


def to_sympy(node: Node, symbols: Mapping[str, sympy.Symbol], text: str = "", *, for_spec: bool = False) -> sympy.Expr:
    """Convert an arithmetic AST to sympy. Unknown names and functions are errors at their position."""
    error = _spec_error(text) if for_spec else _expression_error(text)

    def conv(n: Node) -> sympy.Expr:
        if isinstance(n, Num):
            return _number(n.value)
        if isinstance(n, Name):
            if n.id in symbols:
                return symbols[n.id]
            if n.id in _CONSTANTS:
                return _CONSTANTS[n.id]
            known = ", ".join(sorted(symbols)) or "none"
            raise error(f"unknown name {n.id!r} (known names: {known})", n.pos)
        if isinstance(n, Neg):
            return -conv(n.operand)
        if isinstance(n, BinOp):
            a, b = conv(n.left), conv(n.right)
            if n.op == "+":
                return a + b
            if n.op == "-":
                return a - b
            if n.op == "*":
                return a * b
            if n.op == "/":
                if b == 0:
                    raise error("division by the constant zero", n.pos)
                return a / b
            return a**b
        if isinstance(n, Call):
            if n.fn == "where":
                if len(n.args) != 3:
                    raise error("where(condition, value_if_true, value_if_false) takes 3 arguments", n.pos)
                cond = cond_to_sympy(n.args[0])
                return sympy.Piecewise((conv(n.args[1]), cond), (conv(n.args[2]), True))
            if n.fn not in FUNCTIONS:
                allowed = ", ".join(sorted([*FUNCTIONS, "where"]))
                raise error(f"unknown function {n.fn!r} (allowed: {allowed})", n.pos)
            arity = _ARITY.get(n.fn)
            if arity is not None and len(n.args) != arity:
                raise error(f"{n.fn}() takes {arity} argument(s), got {len(n.args)}", n.pos)
            if n.fn in {"min", "max"} and len(n.args) < 2:
                raise error(f"{n.fn}() takes at least 2 arguments", n.pos)
            return FUNCTIONS[n.fn](*[conv(a) for a in n.args])
        raise error("a comparison or connective is not allowed here (use where(cond, a, b))", n.pos)

    def cond_to_sympy(n: Node):
        if isinstance(n, BoolOp):
            parts = [cond_to_sympy(x) for x in n.items]
            return sympy.And(*parts) if n.op == "and" else sympy.Or(*parts)
        if isinstance(n, Not):
            return sympy.Not(cond_to_sympy(n.operand))
        if isinstance(n, Compare):
            rel = {"<=": sympy.Le, "<": sympy.Lt, ">=": sympy.Ge, ">": sympy.Gt, "==": sympy.Eq}
            parts = []
            for k, op in enumerate(n.ops):
                parts.append(rel[op](conv(n.operands[k]), conv(n.operands[k + 1])))
            return sympy.And(*parts) if len(parts) > 1 else parts[0]
        raise error("expected a condition (a comparison)", n.pos)

    return conv(node)


def check_names(expr: sympy.Expr, allowed: Sequence[str], what: str) -> None:
    """Raise if ``expr`` uses a free symbol outside ``allowed``."""
    extra = sorted(str(s) for s in expr.free_symbols if str(s) not in set(allowed))
    if extra:
        raise ExpressionError(f"{what} uses unknown name(s) {', '.join(extra)}; allowed: {', '.join(allowed)}")


def symbol(name: str) -> sympy.Symbol:
    """The sympy symbol velm uses for a variable name (always real): use this everywhere."""
    return sympy.Symbol(name, real=True)


def exact_floats(expr: sympy.Expr) -> sympy.Expr:
    """Replace every sympy Float by the exact rational of its shortest round-tripping decimal."""
    floats = {f: _number(Fraction(repr(float(f)))) for f in expr.atoms(sympy.Float)}
    return expr.xreplace(floats) if floats else expr


def expr_to_text(expr: sympy.Expr) -> str:
    """Print ``expr`` so that :func:`parse_arith` reads back exactly the same function."""
    return sympy.sstr(exact_floats(sympy.sympify(expr)), order="none")
