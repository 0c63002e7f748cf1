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
import sys
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable, Iterable, Mapping, Sequence

import sympy
from sympy.printing.str import StrPrinter

from velm.errors import ExpressionError, SpecError

__all__ = [
    "as_sympy",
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
    "check_finite",
    "chain",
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
#: the sympy function classes an expression may contain (what the grammar can write and the verifier encloses)
_GRAMMAR_FUNCTIONS = (sympy.sin, sympy.cos, sympy.tan, sympy.exp, sympy.log, sympy.Abs, sympy.tanh, sympy.Min,
                      sympy.Max, sympy.Piecewise)
_KEYWORDS = {"and", "or", "not"}

#: the longest text the parser reads (characters)
MAX_LENGTH = 100_000
#: the deepest nesting of parentheses, function calls, signs, exponents and 'not'
MAX_NESTING = 64
#: the most arguments of one function call (min and max take any number)
MAX_ARGUMENTS = 64
#: the most digits of one number literal, and the largest exponent of one (1e-400 .. 1e400)
MAX_LITERAL_DIGITS = 400
#: the largest constant exponent of a non-constant base (x**64), and the most bits of an exact constant power
MAX_EXPONENT = 64
MAX_POWER_BITS = 1 << 16

_DOUBLE_MAX = Fraction(sys.float_info.max)
_DOUBLE_MAX_SYMPY = sympy.Rational(_DOUBLE_MAX.numerator)
_LITERAL_BOUND = 10**MAX_LITERAL_DIGITS
_EXP_MAX = sympy.Integer(710)  # exp(710) > the largest double
_OR, _AND, _NOT, _CMP = 1, 2, 3, 4
_COMPARISONS = {"<=", "<", ">=", ">", "=="}
_BINARY_LEVEL = {**{c: _CMP for c in _COMPARISONS}, "+": 5, "-": 5, "*": 6, "/": 6}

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
    """Precedence climbing: left-associative chains are loops, so only nesting recurses (a few frames a level)."""

    def __init__(self, text: str, error: Callable[[str, int], Exception]):
        self.text = text
        self.error = error
        self.toks = _tokenise(text, error)
        self.i = 0
        self.depth = 0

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

    def nest(self, pos: int) -> None:
        """Enter one level of nesting (parenthesis, call, sign, exponent, 'not'), refusing past the limit."""
        self.depth += 1
        if self.depth > MAX_NESTING:
            raise self.error(
                f"the expression is nested too deeply (at most {MAX_NESTING} levels of parentheses, "
                "function calls, signs, exponents and 'not')", pos)

    def unnest(self) -> None:
        self.depth -= 1

    # grammar
    def parse_all(self) -> Node:
        if self.tok.kind == "end":
            raise self.error("empty expression", 0)
        node = self.expr(0)
        if self.tok.kind != "end":
            raise self.error(f"unexpected {self.tok.text!r} after a complete expression", self.tok.pos)
        return node

    def _level(self) -> int | None:
        """The binding level of the current token as a binary operator (None if it is not one)."""
        t = self.tok
        if t.kind == "kw":
            return {"or": _OR, "and": _AND}.get(t.text)
        if t.kind == "op":
            return _BINARY_LEVEL.get(t.text)
        return None

    def expr(self, min_level: int) -> Node:
        """Everything that binds at least as tightly as ``min_level`` (the grammar's levels, see the module doc)."""
        left = self.prefix(min_level)
        while True:
            level = self._level()
            if level is None or level < min_level:
                return left
            if level in (_OR, _AND):
                op = self.tok.text
                items = [left]
                while self.at("kw", op):
                    self.take()
                    items.append(self.expr(level + 1))
                left = BoolOp(left.pos, op, tuple(items))
            elif level == _CMP:
                ops: list[str] = []
                operands = [left]
                while self.tok.kind == "op" and self.tok.text in _COMPARISONS:
                    ops.append(self.take().text)
                    operands.append(self.expr(_CMP + 1))
                left = Compare(left.pos, tuple(ops), tuple(operands))
            else:
                t = self.take()
                left = BinOp(t.pos, t.text, left, self.expr(level + 1))

    def prefix(self, min_level: int) -> Node:
        if min_level <= _NOT and self.at("kw", "not"):
            t = self.take()
            self.nest(t.pos)
            node = Not(t.pos, self.expr(_NOT))
            self.unnest()
            return node
        return self.unary()

    def unary(self) -> Node:
        if self.tok.kind == "op" and self.tok.text in {"-", "+"}:
            t = self.take()
            self.nest(t.pos)
            operand = self.unary()
            self.unnest()
            return Neg(t.pos, operand) if t.text == "-" else operand
        return self.power()

    def power(self) -> Node:
        base = self.primary()
        if self.at("op", "**"):
            t = self.take()
            self.nest(t.pos)
            exponent = self.unary()
            self.unnest()
            return BinOp(t.pos, "**", base, exponent)
        return base

    def primary(self) -> Node:
        t = self.tok
        if t.kind == "num":
            self.take()
            return Num(t.pos, _literal(t.text, t.pos, self.error), t.text)
        if t.kind == "name":
            self.take()
            if self.at("op", "("):
                self.nest(self.take().pos)
                args: list[Node] = []
                if not self.at("op", ")"):
                    args.append(self.expr(0))
                    while self.at("op", ","):
                        self.take()
                        if len(args) >= MAX_ARGUMENTS:
                            raise self.error(f"too many arguments (at most {MAX_ARGUMENTS})", self.tok.pos)
                        args.append(self.expr(0))
                self.expect("op", ")")
                self.unnest()
                return Call(t.pos, t.text, tuple(args))
            return Name(t.pos, t.text)
        if t.kind == "op" and t.text == "(":
            self.nest(self.take().pos)
            node = self.expr(0)
            self.expect("op", ")")
            self.unnest()
            return node
        if t.kind == "end":
            raise self.error("the expression ends too early", t.pos)
        raise self.error(f"unexpected {t.text!r}", t.pos)


_LITERAL = re.compile(r"(?P<int>\d*)\.?(?P<frac>\d*)(?:[eE](?P<exp>[+-]?\d+))?\Z")


def _literal(text: str, pos: int, error: Callable[[str, int], Exception]) -> Fraction:
    """The exact value of a number literal, refusing ones with too many digits or too large an exponent."""
    m = _LITERAL.match(text)
    digits = len(m.group("int")) + len(m.group("frac"))
    if digits > MAX_LITERAL_DIGITS:
        raise error(f"a number may have at most {MAX_LITERAL_DIGITS} digits, this one has {digits}", pos)
    exp = m.group("exp")
    if exp is not None and (len(exp.lstrip("+-")) > 6 or abs(int(exp)) > MAX_LITERAL_DIGITS):
        raise error(f"the exponent of this number is out of range (at most {MAX_LITERAL_DIGITS} in magnitude)", pos)
    return Fraction(text)


#: texts longer than this are shown as a window around the error position
_SHOWN = 120


def _excerpt(text: str, pos: int) -> tuple[str, int]:
    """The part of ``text`` shown under an error message, and the caret's column in it."""
    if len(text) <= _SHOWN:
        return text, pos
    start = max(0, min(pos - _SHOWN // 2, len(text) - _SHOWN))
    shown = text[start:start + _SHOWN]
    prefix = "..." if start > 0 else ""
    suffix = "..." if start + _SHOWN < len(text) else ""
    return prefix + shown + suffix, len(prefix) + pos - start


def _expression_error(text: str) -> Callable[[str, int], Exception]:
    def make(message: str, pos: int) -> Exception:
        shown, col = _excerpt(text, pos)
        return ExpressionError(f"{message}\n  {shown}\n  {' ' * col}^")

    return make


def _spec_error(text: str) -> Callable[[str, int], Exception]:
    def make(message: str, pos: int) -> Exception:
        if len(text) <= _SHOWN:
            return SpecError(message, text, pos)
        shown, col = _excerpt(text, pos)
        err = SpecError(f"{message} (at character {pos})", shown, col)
        err.text, err.position = text, pos
        return err

    return make


def parse(text: str, *, for_spec: bool = False) -> Node:
    """Parse ``text`` into an AST (comparisons and connectives allowed). Raises with a caret at the error."""
    if not isinstance(text, str):
        raise (SpecError if for_spec else ExpressionError)(f"expected a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        message = f"the text is too long ({len(text)} characters, at most {MAX_LENGTH})"
        raise SpecError(message) if for_spec else ExpressionError(message)
    error = _spec_error(text) if for_spec else _expression_error(text)
    return _Parser(text, error).parse_all()


def parse_arith(text: str, names: Iterable[str], *, extra_symbols: Mapping[str, sympy.Symbol] | None = None) -> sympy.Expr:
    """Parse an arithmetic expression over ``names`` into sympy, with exact rational constants.

    Comparisons are only allowed inside ``where(cond, a, b)``. The result is checked with :func:`check_finite`.
    """
    node = parse(text)
    symbols = {n: symbol(n) for n in names}
    if extra_symbols:
        symbols.update(extra_symbols)
    expr = to_sympy(node, symbols, text)
    check_finite(expr, "the expression")
    return expr


def _number(value: Fraction) -> sympy.Expr:
    return sympy.Rational(value.numerator, value.denominator)


def chain(node: Node, ops: frozenset[str] | set[str]) -> tuple[Node, list[BinOp]]:
    """The left spine of a left-associative chain: its first operand and the BinOps above it, innermost first.

    ``a - b + c`` is ``(a, [(a - b), ((a - b) + c)])``: walking it needs no recursion however long it is.
    """
    spine: list[BinOp] = []
    while isinstance(node, BinOp) and node.op in ops:
        spine.append(node)
        node = node.left
    spine.reverse()
    return node, spine


_SUM = frozenset({"+", "-"})
_PRODUCT = frozenset({"*", "/"})


def _power(base: sympy.Expr, exponent: sympy.Expr, fail: Callable[[str], Exception]) -> sympy.Expr:
    """``base ** exponent``, refusing powers that would take unbounded time or memory to form exactly."""
    if exponent.is_Number:
        k = abs(exponent)
        if base.is_Rational:
            if base == 0 and exponent.is_negative:
                raise fail("zero to a negative power (a division by zero)")
            if abs(base) != 1 and base != 0:
                bits = max(int(base.p).bit_length(), int(base.q).bit_length())
                if k * bits > MAX_POWER_BITS:
                    raise fail(f"the constant power is too large to compute exactly (more than {MAX_POWER_BITS} bits)")
        elif k > MAX_EXPONENT:
            raise fail(f"the exponent {exponent} is too large (at most {MAX_EXPONENT} in magnitude)")
    return base**exponent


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
            if n.op in _SUM:
                first, spine = chain(n, _SUM)
                terms = [conv(first)]
                terms += [conv(b.right) if b.op == "+" else -conv(b.right) for b in spine]
                return sympy.Add(*terms)
            if n.op in _PRODUCT:
                first, spine = chain(n, _PRODUCT)
                factors = [conv(first)]
                for b in spine:
                    f = conv(b.right)
                    if b.op == "/":
                        if f == 0:
                            raise error("division by the constant zero", b.pos)
                        f = _power(f, sympy.Integer(-1), lambda m: error(m, b.pos))
                    factors.append(f)
                return sympy.Mul(*factors)
            return _power(conv(n.left), conv(n.right), lambda m: error(m, n.pos))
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
            if n.fn in {"min", "max", "Min", "Max"} and len(n.args) < 2:
                raise error(f"{n.fn}() takes at least 2 arguments", n.pos)
            args = [conv(a) for a in n.args]
            if n.fn == "exp" and args[0].is_Rational and args[0] > _EXP_MAX:
                raise error(f"exp of the constant {float(args[0]):.6g} overflows double precision", n.pos)
            return FUNCTIONS[n.fn](*args)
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

    def checked(n: Node) -> sympy.Expr:
        try:
            return _plain_conditions(conv(n))
        except (ValueError, TypeError, ArithmeticError) as exc:  # sympy refusing e.g. min() of a complex constant
            raise error(f"this expression cannot be formed: {str(exc)[:200]}", n.pos) from None
        except RecursionError:  # sympy's own evaluation of constants such as tan(exp(1e308)); not our nesting
            raise error("sympy cannot decide this expression's constants (e.g. a function of a huge constant)",
                        n.pos) from None

    return checked(node)


_COMPOUND_CONDITIONS = (sympy.ITE, sympy.Xor, sympy.Implies, sympy.Equivalent)


def _plain_conditions(expr: sympy.Basic) -> sympy.Basic:
    """Conditions with and/or/not only: sympy folds a where() inside a comparison into ITE, which numpy's
    printer (lambdify) and the grammar cannot write."""
    if isinstance(expr, sympy.Basic) and expr.has(*_COMPOUND_CONDITIONS):
        return expr.replace(lambda x: isinstance(x, _COMPOUND_CONDITIONS), lambda x: x.to_nnf())
    return expr


def check_finite(expr: sympy.Basic, what: str) -> None:
    """Raise ExpressionError unless ``expr`` is a real expression whose constants are finite doubles.

    Refuses ``zoo``/``oo``/``nan`` (a constant division by zero, ``log(0)``), the imaginary unit
    (``sqrt(-1)``), functions sympy rewrote out of the grammar (``cos(sqrt(-9))`` is ``cosh(3)``), exact constants beyond the double range (which would simulate as inf) and exact constants
    whose numerator or denominator has more than MAX_LITERAL_DIGITS digits (they could not be written back).
    """
    if not isinstance(expr, sympy.Expr):
        raise ExpressionError(f"{what} is not an arithmetic expression (got {type(expr).__name__})")
    if expr.has(sympy.zoo, sympy.oo, -sympy.oo, sympy.nan):
        raise ExpressionError(f"{what} is not finite ({sympy.sstr(expr)[:200]}): a constant division by zero, "
                              "log(0) or an infinite constant")
    if expr.has(sympy.I):
        raise ExpressionError(f"{what} is not real ({sympy.sstr(expr)[:200]}): e.g. sqrt or log of a negative constant")
    other = sorted({type(f).__name__ for f in expr.atoms(sympy.Function) if not isinstance(f, _GRAMMAR_FUNCTIONS)})
    if other:
        raise ExpressionError(f"{what} simplifies to function(s) outside the grammar ({', '.join(other)}), "
                              "e.g. cos of an imaginary constant becoming cosh: rewrite it")
    for number in expr.atoms(sympy.Number):
        if abs(number) > _DOUBLE_MAX_SYMPY:
            raise ExpressionError(f"{what} has a constant too large for double precision")
        if number.is_Rational and max(abs(int(number.p)), int(number.q)) >= _LITERAL_BOUND:
            raise ExpressionError(f"{what} has an exact constant with more than {MAX_LITERAL_DIGITS} digits in its "
                                  "numerator or denominator (it could not be written back as a number)")


def check_names(expr: sympy.Expr, allowed: Sequence[str], what: str) -> None:
    """Raise if ``expr`` uses a free symbol outside ``allowed``."""
    extra = sorted(str(s) for s in expr.free_symbols if str(s) not in set(allowed))
    if extra:
        raise ExpressionError(f"{what} uses unknown name(s) {', '.join(extra)}; allowed: {', '.join(allowed)}")


def symbol(name: str) -> sympy.Symbol:
    """The sympy symbol velm uses for a variable name (always real): use this everywhere."""
    return sympy.Symbol(name, real=True)


def numpy_ready(expr: sympy.Expr) -> sympy.Expr:
    """``expr`` with integers beyond int64 as 17-digit floats: numpy turns such a Python int into an object
    array, on which ``np.exp`` and the other ufuncs raise TypeError (simulation only; the verifier is exact)."""
    big = {i: sympy.Float(i, 17) for i in expr.atoms(sympy.Integer) if abs(i) >= 2**62}
    if not big:
        return expr
    with sympy.evaluate(False):  # exp(Float) would be evaluated at once, and exp(exp(10**30)) never ends
        return expr.xreplace(big)


def exact_floats(expr: sympy.Expr) -> sympy.Expr:
    """Replace every sympy Float by the exact rational of its shortest round-tripping decimal."""
    floats = {f: _number(Fraction(repr(float(f)))) for f in expr.atoms(sympy.Float)}
    return expr.xreplace(floats) if floats else expr


class _TextPrinter(StrPrinter):
    """sympy's string printer, with the conditional forms written in velm's grammar (where/and/or/not/==)."""

    def _print_Piecewise(self, expr):
        *pieces, (last, last_cond) = expr.args
        if last_cond != sympy.true:
            raise ExpressionError(f"cannot write {expr} as where(): its last piece has no 'otherwise' branch")
        text = self._print(last)
        for value, cond in reversed(pieces):
            text = f"where({self._print(cond)}, {self._print(value)}, {text})"
        return text

    def _print_And(self, expr):
        return " and ".join(f"({self._print(a)})" for a in expr.args)

    def _print_Or(self, expr):
        return " or ".join(f"({self._print(a)})" for a in expr.args)

    def _print_Not(self, expr):
        return f"not ({self._print(expr.args[0])})"

    def _print_BooleanFunction(self, expr):  # ITE, Xor, Implies, Equivalent: as and/or/not
        return f"({self._print(expr.to_nnf())})"

    def _print_Equality(self, expr):
        return f"{self._print(expr.lhs)} == {self._print(expr.rhs)}"

    def _print_Unequality(self, expr):
        return f"not ({self._print(expr.lhs)} == {self._print(expr.rhs)})"

    def _print_BooleanTrue(self, expr):
        return "0 <= 0"

    def _print_BooleanFalse(self, expr):
        return "1 <= 0"


def as_sympy(expr: Any) -> sympy.Expr:
    """``expr`` (a SymPy object or a number) as a SymPy expression; never text, which ``sympy.sympify`` would
    evaluate as Python: parse text with :func:`parse_arith`."""
    try:
        return sympy.sympify(expr, strict=True)
    except sympy.SympifyError:
        raise ExpressionError(f"expected a SymPy expression or a number, got {type(expr).__name__} "
                              f"{str(expr)[:80]!r}; parse text with velm.expr.parse_arith") from None


def expr_to_text(expr: sympy.Expr) -> str:
    """Print ``expr`` so that :func:`parse_arith` reads back exactly the same function."""
    return _TextPrinter({"order": "none"}).doprint(exact_floats(as_sympy(expr)))
