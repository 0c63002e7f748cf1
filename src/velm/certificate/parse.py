"""A whitelist reading of expression and formula text for the certificate checker (never eval).

The text is parsed by Python's own ``ast`` module and every node is checked against a short whitelist:
numbers, the given names, ``pi`` and ``E``, ``+ - * / **``, the functions sin cos tan exp log sqrt tanh
abs/Abs min/Min max/Max and ``where(cond, a, b)``, comparisons (chains too), ``and``/``or``/``not``. Decimal
literals are read exactly from their source text (``0.1`` is 1/10); constant sub-expressions are folded in
exact rationals. The result is a tree of tuples; :func:`value` and :func:`truth` evaluate it with the slope
arithmetic of :mod:`velm.certificate.arith`.
"""

from __future__ import annotations

import ast
from fractions import Fraction

from velm.certificate.arith import Slope, iv_e, iv_of_fraction, iv_pi

__all__ = ["parse_expr", "parse_formula", "value", "truth", "ParseError"]

MAX_TEXT = 200_000
MAX_POWER = 64
_UNARY = {"sin", "cos", "tan", "exp", "log", "sqrt", "tanh"}
_BIN = {ast.Add: "add", ast.Sub: "sub", ast.Mult: "mul", ast.Div: "div", ast.Pow: "pow"}
_CMP = {ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "=="}


class ParseError(ValueError):
    pass


def parse_expr(text: str, names: set[str]) -> tuple:
    return _Reader(text, names).arith(_tree(text))


def parse_formula(text: str, names: set[str]) -> tuple:
    return _Reader(text, names).logic(_tree(text))


def _tree(text: str) -> ast.AST:
    if not isinstance(text, str) or len(text) > MAX_TEXT:
        raise ParseError("the text is not a string of at most 200000 characters")
    try:
        return ast.parse(text.strip(), mode="eval").body
    except (SyntaxError, RecursionError, MemoryError) as exc:
        raise ParseError(f"cannot parse {text[:80]!r}: {exc}") from None


class _Reader:
    def __init__(self, text: str, names: set[str]):
        self.text, self.names = text.strip(), names

    def fail(self, node: ast.AST, why: str) -> ParseError:
        return ParseError(f"{why} at column {getattr(node, 'col_offset', 0)} of {self.text[:80]!r}")

    def logic(self, node: ast.AST) -> tuple:
        if isinstance(node, ast.BoolOp):
            return ("and" if isinstance(node.op, ast.And) else "or", [self.logic(v) for v in node.values])
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            return ("not", self.logic(node.operand))
        if isinstance(node, ast.Compare):
            ops = []
            for op in node.ops:
                if type(op) not in _CMP:
                    raise self.fail(node, f"comparison {type(op).__name__} not allowed")
                ops.append(_CMP[type(op)])
            return ("cmp", [self.arith(node.left)] + [self.arith(c) for c in node.comparators], ops)
        raise self.fail(node, "expected a comparison, and, or, not")

    def arith(self, node: ast.AST) -> tuple:
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise self.fail(node, "only numbers are allowed as constants")
            if isinstance(node.value, int):
                return ("num", Fraction(node.value))
            return ("num", Fraction(ast.get_source_segment(self.text, node)))   # the decimal, exactly
        if isinstance(node, ast.Name):
            if node.id in self.names:
                return ("var", node.id)
            if node.id in ("pi", "E"):
                return ("const", node.id)
            raise self.fail(node, f"unknown name {node.id!r}")
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            a = self.arith(node.operand)
            if isinstance(node.op, ast.UAdd):
                return a
            return ("num", -a[1]) if a[0] == "num" else ("neg", a)
        if isinstance(node, ast.BinOp) and type(node.op) in _BIN:
            return self.binop(node, _BIN[type(node.op)], self.arith(node.left), self.arith(node.right))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and not node.keywords:
            return self.call(node, node.func.id)
        raise self.fail(node, f"{type(node).__name__} not allowed")

    def binop(self, node: ast.AST, op: str, a: tuple, b: tuple) -> tuple:
        if op == "pow":
            if b[0] != "num":
                raise self.fail(node, "an exponent must be a constant")
            if abs(b[1]) > MAX_POWER:
                raise self.fail(node, f"an exponent larger than {MAX_POWER}")
            if a[0] == "num" and b[1].denominator == 1 and (a[1] != 0 or b[1] >= 0):
                return ("num", a[1] ** int(b[1]))
            return ("pow", a, b[1])
        if a[0] == "num" and b[0] == "num" and not (op == "div" and b[1] == 0):
            x, y = a[1], b[1]
            return ("num", x + y if op == "add" else x - y if op == "sub" else x * y if op == "mul" else x / y)
        return (op, a, b)

    def call(self, node: ast.Call, f: str) -> tuple:
        f = {"Abs": "abs", "Min": "min", "Max": "max"}.get(f, f)
        args = node.args
        if f == "where" and len(args) == 3:
            return ("where", self.logic(args[0]), self.arith(args[1]), self.arith(args[2]))
        if f in ("min", "max") and len(args) >= 2:
            return (f, [self.arith(a) for a in args])
        if (f in _UNARY or f == "abs") and len(args) == 1:
            return (f, self.arith(args[0]))
        raise self.fail(node, f"function {f!r} with {len(args)} argument(s) not allowed")


def value(t: tuple, env: dict) -> Slope:
    """The slope form of an arithmetic tree over ``env`` (names -> Slope)."""
    k = t[0]
    if k == "var":
        return env[t[1]]
    if k == "num":
        return Slope.const(iv_of_fraction(t[1]))
    if k == "const":
        return Slope.const(iv_pi() if t[1] == "pi" else iv_e())
    if k == "neg":
        return -value(t[1], env)
    if k in ("add", "sub", "mul", "div"):
        a, b = value(t[1], env), value(t[2], env)
        return a + b if k == "add" else a - b if k == "sub" else a * b if k == "mul" else a / b
    if k == "pow":
        a, q = value(t[1], env), t[2]
        return a.power(int(q)) if q.denominator == 1 else a.rpower(q)
    if k == "abs":
        return value(t[1], env).absolute()
    if k in ("min", "max"):
        out = value(t[1][0], env)
        for a in t[1][1:]:
            out = out.maximum(value(a, env)) if k == "max" else out.minimum(value(a, env))
        return out
    if k == "where":
        c = truth(t[1], env)
        if c is True:
            return value(t[2], env)
        if c is False:
            return value(t[3], env)
        return value(t[2], env).either(value(t[3], env))
    return value(t[1], env).apply(k)


def truth(t: tuple, env: dict) -> bool | None:
    """Three-valued truth over every point of the box the values in ``env`` enclose: True (holds at every
    point), False (holds at none), None (not decided)."""
    k = t[0]
    if k == "not":
        c = truth(t[1], env)
        return None if c is None else not c
    if k in ("and", "or"):
        vals = [truth(c, env) for c in t[1]]
        if k == "and":
            return False if False in vals else (True if all(v is True for v in vals) else None)
        return True if True in vals else (False if all(v is False for v in vals) else None)
    vals = [value(a, env).v for a in t[1]]
    out: bool | None = True
    for a, op, b in zip(vals, t[2], vals[1:]):
        c = _compare(a, op, b)
        if c is False:
            return False
        if c is None:
            out = None
    return out


def _compare(a, op: str, b) -> bool | None:
    if op in (">", ">="):
        a, b, op = b, a, "<" if op == ">" else "<="
    if op == "<":
        return True if a.hi < b.lo else (False if a.lo >= b.hi else None)
    if op == "<=":
        return True if a.hi <= b.lo else (False if a.lo > b.hi else None)
    if a.lo == a.hi == b.lo == b.hi:
        return True
    return False if (a.hi < b.lo or b.hi < a.lo) else None
