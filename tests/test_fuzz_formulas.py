"""Fuzzing the formula and expression parsers: only velm errors, never eval, never a hang.

Small by default (a few seconds); ``-m slow`` runs the large version (counts printed with ``-s``).
"""

from __future__ import annotations

import random

import numpy as np
import pytest
import sympy

from fuzz_tools import Tally, assert_clean, check, mutate_text, random_arith, random_tokens
from velm.benchmarks import card, names
from velm.errors import VelmError
from velm.expr import expr_to_text, parse_arith, symbol
from velm.spec import parse

STATE = ["x", "y", "theta"]
SEED_FORMULAS = [card(n).spec for n in names()] + [
    "abs(x) <= 1", "-1 <= x <= 1 and abs(y) < 2", "not (x > 1 or y < -1)", "(x - 1)**2 + y**2 <= 4",
    "abs(x - y) + abs(x + y) <= 3 or theta >= 0.5", "2*x/3 - y <= 0.1", "x <= 1 or 2 <= 1",
]


def _formula(rng: random.Random) -> str:
    def side():
        if rng.random() < 0.3:
            return random_arith(rng, STATE, depth=rng.randint(2, 5))
        terms = [rng.choice(["x", "y", "abs(x)", "x**2", "y*theta", "2*theta", "0.4", "abs(x - y)", "-1.5", "x/3"])
                 for _ in range(rng.randint(1, 3))]
        return " + ".join(terms)

    def cmp():
        return f"{side()} {rng.choice(['<=', '<', '>=', '>', '=='])} {side()}"

    parts = [cmp() for _ in range(rng.randint(1, 4))]
    text = parts[0]
    for p in parts[1:]:
        text = f"{text} {rng.choice(['and', 'or'])} {'not ' if rng.random() < 0.2 else ''}({p})"
    return text


def _inputs(rng: random.Random, n: int):
    for k in range(n):
        kind = k % 4
        if kind == 0:
            yield _formula(rng)
        elif kind == 1:
            text = rng.choice(SEED_FORMULAS)
            for _ in range(rng.randint(1, 4)):
                text = mutate_text(rng, text, STATE)
            yield text
        elif kind == 2:
            yield random_tokens(rng, STATE, rng.randint(1, 30))
        else:
            yield mutate_text(rng, _formula(rng), STATE)


def _run(n: int, seed: int) -> tuple[Tally, Tally]:
    rng = random.Random(seed)
    formulas, expressions = Tally(), Tally()
    names_of = {n: list(dict.fromkeys([*STATE, *card(n).state_names])) for n in names()}
    for text in _inputs(rng, n):
        check(formulas, lambda t: parse(t, STATE), text)
    for k, text in enumerate(_inputs(rng, n)):
        # the same texts as card expressions (comparisons are only allowed inside where(...))
        arith = text if k % 2 else random_arith(rng, STATE, depth=0)
        check(expressions, lambda t: _round_trip(t, names_of["pendulum"]), arith)
    return formulas, expressions


def _round_trip(text: str, names: list[str]) -> None:
    """An accepted expression prints (as in a model file) into text that parses back to the same function."""
    e = parse_arith(text, names)
    printed = expr_to_text(e)
    try:
        again = parse_arith(printed, names)
    except VelmError as exc:
        if any(abs(c) > 1e300 for c in e.atoms(sympy.Rational)):
            # a known limit: sympy distributes a numeric factor over a sum when the printed text is read
            # (2*(x - 1e308) becomes 2*x - 2e308), which can push a constant near the double maximum past it
            return
        raise AssertionError(f"printed text does not parse back: {printed!r}: {exc}") from None
    if again != e:  # e.g. sympy's ITE printed as and/or: compare the functions at random points
        syms = [symbol(n) for n in names]
        points = np.random.default_rng(0).uniform(-3, 3, (len(names), 64))
        with np.errstate(all="ignore"):
            a = np.broadcast_to(np.asarray(sympy.lambdify(syms, e, "numpy")(*points), dtype=float), (64,))
            b = np.broadcast_to(np.asarray(sympy.lambdify(syms, again, "numpy")(*points), dtype=float), (64,))
        assert np.allclose(a, b, equal_nan=True), (printed, e, again)


def test_fuzz_formulas_and_expressions_small():
    formulas, expressions = _run(300, seed=1)
    assert_clean(formulas, "formulas")
    assert_clean(expressions, "expressions")
    assert formulas.accepted > 30 and formulas.refused > 30  # the generator reaches both outcomes


@pytest.mark.slow
def test_fuzz_formulas_and_expressions_large():
    formulas, expressions = _run(10_000, seed=2)
    assert_clean(formulas, "formulas")
    assert_clean(expressions, "expressions")
