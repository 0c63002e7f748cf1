"""Text never reaches ``sympy.sympify`` (which would evaluate it as Python): the entry points that take SymPy
expressions refuse a string with an ExpressionError."""

import pytest
import sympy

from velm.errors import ExpressionError
from velm.expr import as_sympy, expr_to_text
from velm.interval import Interval, eval_sympy
from velm.reach.program import compile_program

HOSTILE = "__import__('os').system('echo pwned')"


def test_as_sympy_keeps_expressions_and_numbers():
    x = sympy.Symbol("x")
    assert as_sympy(x + 1) == x + 1 and as_sympy(2) == 2 and as_sympy(0.5) == sympy.Float(0.5)


@pytest.mark.parametrize("call", [
    lambda: as_sympy(HOSTILE),
    lambda: expr_to_text(HOSTILE),
    lambda: eval_sympy(HOSTILE, {}),
    lambda: compile_program([HOSTILE], [sympy.Symbol("x")]),
])
def test_text_is_refused(call):
    with pytest.raises(ExpressionError, match="parse text with velm.expr.parse_arith"):
        call()


def test_interval_evaluation_still_works():
    x = sympy.Symbol("x")
    r = eval_sympy(2 * x + 1, {x: Interval(0.0, 1.0)})
    assert r.lo <= 1.0 and r.hi >= 3.0
