"""Parse a safety formula into negation normal form: a tree of and/or over :class:`Atom` s.

Built on the shared safe parser :func:`velm.expr.parse` (no eval, no sympy parsing of user text). Steps:
``not`` is pushed to the comparisons (De Morgan; ``not (a <= b)`` is ``a > b``); chains ``a <= b < c`` become
conjunctions; each comparison becomes ``g = lhs - rhs`` (``<=``/``<``) or ``rhs - lhs`` (``>=``/``>``);
abs terms are eliminated exactly (``|e| = max(e, -e)``: a positive abs term gives a conjunction over its two
signs, a negative one a disjunction), so ``abs(x) <= c`` is ``x - c <= 0 and -x - c <= 0``.
"""

from __future__ import annotations

import itertools
import re
from typing import Sequence

import sympy

from velm import expr as E
from velm.errors import SpecError
from velm.spec._sides import Side, _children, convert, leftmost
from velm.spec.atom import Atom

#: the most abs() terms one comparison may have (it expands into 2**k atoms)
MAX_ABS_TERMS = 4
#: the longest formula text (characters) and the most distinct atoms of its normal form
MAX_FORMULA_LENGTH = 10_000
MAX_ATOMS = 1_000

_NAME = re.compile(r"[A-Za-z_][A-Za-z_0-9]*\Z")
_NEGATED = {"<=": ">", "<": ">=", ">=": "<", ">": "<="}

# A tree is ("atom", index) | ("and", (tree, ...)) | ("or", (tree, ...)).
Tree = tuple


def check_names(names: Sequence[str]) -> tuple[str, ...]:
    """Validate the state variable names (identifiers, unique, not and/or/not)."""
    if isinstance(names, str):
        raise SpecError(f"the state names must be a sequence of strings, got the string {names!r}")
    try:
        out = tuple(str(n) if isinstance(n, str) else n for n in names)
    except TypeError:
        raise SpecError(f"the state names must be a sequence of strings, got {names!r}") from None
    if not out:
        raise SpecError("a safety formula needs at least one state variable name")
    for n in out:
        if not isinstance(n, str) or not _NAME.match(n) or n in {"and", "or", "not"}:
            raise SpecError(f"invalid state variable name {n!r}: use letters, digits and '_' (not and/or/not)")
    dup = sorted({n for n in out if out.count(n) > 1})
    if dup:
        raise SpecError(f"duplicate state variable name(s): {', '.join(dup)}")
    return out


class _Builder:
    def __init__(self, text: str, names: tuple[str, ...]):
        self.text = text
        self.names = names
        self.symbols = [E.symbol(n) for n in names]
        self.by_name = dict(zip(names, self.symbols))
        self.atoms: list[Atom] = []
        self._index: dict[tuple[sympy.Expr, bool], int] = {}

    def fail(self, message: str, pos: int) -> SpecError:
        return SpecError(message, self.text, pos)

    # ------------------------------------------------------------------ logic
    def logic(self, node: E.Node, negate: bool) -> Tree:
        if isinstance(node, E.BoolOp):
            op = node.op if not negate else ("or" if node.op == "and" else "and")
            return _join(op, [self.logic(item, negate) for item in node.items])
        if isinstance(node, E.Not):
            return self.logic(node.operand, not negate)
        if isinstance(node, E.Compare):
            return self.compare(node, negate)
        kind = "a number" if isinstance(node, E.Num) else "an arithmetic expression"
        raise self.fail(f"expected a comparison such as 'x <= 1' here, found {kind}", leftmost(node))

    def compare(self, node: E.Compare, negate: bool) -> Tree:
        sides = [convert(o, self.by_name, self.text) for o in node.operands]
        parts = []
        for k, op in enumerate(node.ops):
            pos_left = leftmost(node.operands[k])
            if op == "==":
                pos = self.text.rfind("==", 0, leftmost(node.operands[k + 1]))
                raise self.fail(
                    "'==' is not supported: an equality is not useful as a safe set; "
                    "use a band such as 'abs(x - 1) <= 0.01'",
                    pos if pos >= 0 else pos_left,
                )
            if negate:
                op = _NEGATED[op]
            g = self.excess(sides[k], sides[k + 1], op)
            if not g.has_symbols and (_mentions_a_name(node.operands[k]) or _mentions_a_name(node.operands[k + 1])):
                raise self.fail("the state variables cancel out: this comparison does not depend on the state", pos_left)
            parts.append(self.expand(g, op in {"<", ">"}, pos_left))
        return _join("or" if negate else "and", parts)

    @staticmethod
    def excess(a: Side, b: Side, op: str) -> Side:
        """g with the comparison meaning g <= 0 (or g < 0)."""
        return a.plus(b.scale(sympy.Integer(-1))) if op in {"<=", "<"} else b.plus(a.scale(sympy.Integer(-1)))

    def expand(self, g: Side, strict: bool, pos: int) -> Tree:
        """Eliminate the abs terms of ``g`` exactly: a tree of atoms."""
        if len(g.abs_terms) > MAX_ABS_TERMS:
            raise self.fail(f"too many abs() terms in one comparison (at most {MAX_ABS_TERMS})", g.abs_terms[MAX_ABS_TERMS][2])
        pos_terms = [(c, e) for c, e, _ in g.abs_terms if c > 0]
        neg_terms = [(c, e) for c, e, _ in g.abs_terms if c < 0]
        conj = []
        for signs_p in itertools.product((1, -1), repeat=len(pos_terms)):
            base = g.rest + sum((s * c * e for s, (c, e) in zip(signs_p, pos_terms)), sympy.Integer(0))
            disj = []
            for signs_n in itertools.product((1, -1), repeat=len(neg_terms)):
                expr = base + sum((s * c * e for s, (c, e) in zip(signs_n, neg_terms)), sympy.Integer(0))
                disj.append(self.atom(expr, strict, pos))
            conj.append(_join("or", disj))
        return _join("and", conj)

    def atom(self, g: sympy.Expr, strict: bool, pos: int) -> Tree:
        try:
            atom = Atom(g, strict, self.names, self.symbols, pos)
        except OverflowError:
            raise self.fail("a number in this comparison is too large for double precision", pos) from None
        key = (atom.expr, atom.strict)
        if key not in self._index:
            if len(self.atoms) >= MAX_ATOMS:
                raise self.fail(f"the formula has too many distinct comparisons (at most {MAX_ATOMS} after "
                                "expanding abs terms)", pos)
            self._index[key] = len(self.atoms)
            self.atoms.append(atom)
        return ("atom", self._index[key])


def _mentions_a_name(node: E.Node) -> bool:
    stack = [node]
    while stack:
        n = stack.pop()
        if isinstance(n, E.Name):
            return True
        stack.extend(_children(n))
    return False


def _join(op: str, items: list[Tree]) -> Tree:
    flat: list[Tree] = []
    for t in items:
        if t[0] == op:
            flat.extend(t[1])
        elif t not in flat:
            flat.append(t)
    out: list[Tree] = []
    for t in flat:
        if t not in out:
            out.append(t)
    return out[0] if len(out) == 1 else (op, tuple(out))


def build(text: str, names: Sequence[str]) -> tuple[tuple[str, ...], tuple[Atom, ...], Tree]:
    """Parse ``text`` over ``names``: the checked names, the atoms and the and/or tree over their indices."""
    names = check_names(names)
    if not isinstance(text, str):
        raise SpecError(f"a safety formula must be a string, got {type(text).__name__}")
    if not text.strip():
        raise SpecError("the safety formula is empty", text, 0)
    if len(text) > MAX_FORMULA_LENGTH:
        raise SpecError(f"the safety formula is too long ({len(text)} characters, at most {MAX_FORMULA_LENGTH})")
    node = E.parse(text, for_spec=True)
    builder = _Builder(text, names)
    tree = builder.logic(node, negate=False)
    return names, tuple(builder.atoms), tree
