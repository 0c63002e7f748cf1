"""The interval layer and the reach engine take every rounding constant from velm.rounding: no power of two,
no ``1 + c U`` factor and no machine epsilon written as a literal in their sources."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import velm

SRC = Path(velm.__file__).parent
FILES = [SRC / "interval.py"] + sorted(p for p in (SRC / "reach").glob("*.py") if p.name not in ("cases.py", "bench.py"))
PATTERNS = [
    re.compile(r"\b2(\.0)?\s*\*\*\s*\(?\s*-\s*\d+"),  # 2.0**-52, 2 ** -1074, 2**(-40)
    re.compile(r"\b1(\.0)?\s*\+\s*\d+(\.\d*)?\s*\*\s*(U|u|_U)\b"),  # 1 + 8 * U
    re.compile(r"finfo\([^)]*\)\.eps|sys\.float_info\.epsilon"),
    re.compile(r"\b(2\.220446|1\.110223|4\.940656)"),  # the values themselves
]


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_no_rounding_literal(path):
    bad = [(i + 1, line.strip()) for i, line in enumerate(path.read_text().splitlines())
           if any(p.search(line) for p in PATTERNS)]
    assert not bad, f"{path.name}: rounding constants belong in velm.rounding: {bad}"


def test_the_patterns_catch_the_old_literals():
    for text in ("U = 2.0**-53", "x ** n * (1.0 + 40 * 2.0 ** -52) + 2.0 ** -1060", "r * (1.0 + 8 * U)",
                 "g * (1.0 + 2.0**-40)", "np.finfo(float).eps"):
        assert any(p.search(text) for p in PATTERNS), text
