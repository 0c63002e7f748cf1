"""The sound core velm.rounding: no rounding literal outside it, its helpers against exact rationals and
200-bit balls (python-flint), and mutations of it that the enclosures' containment checks catch."""

from __future__ import annotations

import io
import math
import re
import tokenize
import types
from fractions import Fraction
from pathlib import Path

import flint
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import velm.rounding as R
from velm.control import coords
from velm.model import SymbolicModel
from velm.shield import pointeval
from velm.shield.pointeval import PointEnclosure
from velm.spec import _compile as spec_compile
from velm.spec import parse

flint.ctx.prec = 200

SRC = Path(R.__file__).resolve().parent
U = Fraction(1, 2**53)
ETA = Fraction(1, 2**1074)

# ------------------------------------------------------------------------------------- (a) no literals

#: the exponents of the rounding constants the core owns: 2^-N
_EXPONENTS = {40, 52, 53, 900, 1022, 1060, 1074}
_VALUES = {2.0**-n for n in _EXPONENTS}
_ATTR = re.compile(r"finfo\s*\(.*\)\s*\.\s*eps\b|float_info\s*\.\s*epsilon\b")


def _code_tokens(text: str) -> list[tokenize.TokenInfo]:
    skip = {tokenize.COMMENT, tokenize.STRING, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
            tokenize.ENDMARKER}
    return [t for t in tokenize.generate_tokens(io.StringIO(text).readline) if t.type not in skip]


def _number(tok: tokenize.TokenInfo) -> float | None:
    if tok.type != tokenize.NUMBER:
        return None
    try:
        return float(tok.string.replace("_", ""))
    except ValueError:  # complex or otherwise not a float literal
        return None


def rounding_literals(text: str) -> list[tuple[int, str]]:
    """(line, what) for every rounding constant written as a literal in Python source ``text`` (code only:
    comments and strings are skipped): ``2**-N`` in any spelling (``2.0 ** -N``, ``2**(-N)``, ``ldexp(1, -N)``),
    a float literal equal to 2^-N, ``finfo(...).eps`` and ``sys.float_info.epsilon``."""
    toks = _code_tokens(text)
    hits = []
    for k, t in enumerate(toks):
        v = _number(t)
        if v is not None and v in _VALUES:
            hits.append((t.start[0], t.string))
        window = [x.string for x in toks[k:k + 6]]
        if v == 2.0 and window[1:2] == ["**"]:
            rest = [w for w in window[2:] if w != "("]
            if rest[:1] == ["-"] and len(rest) > 1 and rest[1].isdigit() and int(rest[1]) in _EXPONENTS:
                hits.append((t.start[0], f"2**-{rest[1]}"))
        if t.string == "ldexp" and len(window) >= 6 and window[1] == "(" and _number(toks[k + 2]) == 1.0:
            if window[3:5] == [",", "-"] and window[5].isdigit() and int(window[5]) in _EXPONENTS:
                hits.append((t.start[0], f"ldexp(1, -{window[5]})"))
    by_line: dict[int, list[str]] = {}
    for t in toks:
        by_line.setdefault(t.start[0], []).append(t.string)
    for i, words in sorted(by_line.items()):
        found = _ATTR.search(" ".join(words))
        if found:
            hits.append((i, found.group(0)))
    return sorted(hits)


def test_the_literal_scan_finds_every_spelling():
    text = "\n".join(["a = 2**-52", "b = 2.0 ** -1060  # margin", "c = 2 ** (-53)", "d = 1.1102230246251565e-16",
                      "e = np.finfo(np.float64).eps", "f = sys.float_info.epsilon", "g = math.ldexp(1.0, -1074)",
                      "h = 9.094947017729282e-13", "i = 2.0**-20", "j = '2**-52'", "# 2**-52", "k = 2**-5"])
    assert [line for line, _ in rounding_literals(text)] == [1, 2, 3, 4, 5, 6, 7, 8]


def test_no_rounding_literal_outside_the_core():
    hits = []
    for path in sorted(SRC.rglob("*.py")):
        if path.name == "rounding.py" and path.parent == SRC:
            continue
        for line, what in rounding_literals(path.read_text()):
            hits.append(f"{path.relative_to(SRC.parent)}:{line}: {what}")
    assert not hits, "rounding constants written outside velm/rounding.py (import them from there):\n" + "\n".join(hits)


# ---------------------------------------------------------------------------- (b) the core, exactly

@settings(max_examples=300, deadline=None)
@given(st.integers(-10**40, 10**40), st.integers(1, 10**40), st.integers(-400, 400))
def test_enclose_rational_is_the_tightest_pair(p, q, e10):
    value = Fraction(p, q) * Fraction(10) ** e10  # from far below the subnormals to far beyond the double range
    lo, hi = R.enclose_rational(value)
    assert lo <= hi
    assert (lo == -math.inf or Fraction(lo) <= value) and (hi == math.inf or value <= Fraction(hi))
    assert hi == lo or R.up(lo) == hi  # no double strictly between: the tightest pair
    assert (lo == hi) == (math.isfinite(lo) and Fraction(lo) == value)


def test_enclose_rational_at_the_edges():
    big = Fraction(R.FLOAT_MAX)
    assert R.enclose_rational(big) == (R.FLOAT_MAX, R.FLOAT_MAX)
    assert R.enclose_rational(big + 1) == (R.FLOAT_MAX, math.inf)
    assert R.enclose_rational(-big * 10**300) == (-math.inf, -R.FLOAT_MAX)
    assert R.enclose_rational(ETA / 3) == (0.0, R.ETA)
    assert R.enclose_rational(-ETA / 3) == (-R.ETA, 0.0)
    assert R.enclose_rational(ETA * 5) == (5 * R.ETA, 5 * R.ETA)
    assert R.enclose_rational(Fraction(0)) == (0.0, 0.0)
    lo, hi = R.enclose_rational(Fraction(1, 10))
    assert Fraction(lo) < Fraction(1, 10) < Fraction(hi) and hi == R.up(lo)


def test_constants_are_what_their_names_say():
    assert Fraction(R.U) == U and Fraction(R.ULP) == 2 * U and R.up(1.0) - 1.0 == R.ULP
    assert Fraction(R.ETA) == ETA and R.down(R.ETA) == 0.0
    assert Fraction(R.TINY) >= 16 * ETA  # 16 ulps of a subnormal result
    assert R.ETA_FLOOR >= np.finfo(np.float64).tiny and Fraction(R.ETA_FLOOR) >= 2**64 * ETA  # normal, >> chain * ETA
    assert Fraction(R.LIBM_REL) == R.LIBM_ULPS * 2 * U
    assert R.FLOAT_MAX == float(np.finfo(np.float64).max) and math.isinf(R.up(R.FLOAT_MAX))
    assert R.VELTKAMP_SPLIT == 2**27 + 1


@pytest.mark.parametrize("m", [0, 1, 2, 3, 7, 10, 64, 100, 1000, 12345, 10**6, 2**40])
def test_gamma_bounds_m_u_over_one_minus_m_u(m):
    exact = m * U / (1 - m * U)
    assert Fraction(R.gamma(m)) >= exact
    assert Fraction(R.gamma(m)) <= exact * (1 + Fraction(1, 2**39)) + ETA  # and not needlessly large


def test_gamma_rejects_negative_lengths():
    with pytest.raises(ValueError):
        R.gamma(-1)


@pytest.mark.parametrize("chain", [1, 2, 3, 5, 10, 40, 100, 1000])
def test_up_factor_undoes_a_chain_of_roundings(chain):
    """A round-to-nearest chain of ``chain`` operations on non-negative numbers is at least (1 - U)^chain times
    the exact value; multiplying by up_factor(chain) brings it back above."""
    assert Fraction(R.up_factor(chain)) * (1 - U) ** chain >= 1


_DOUBLES = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True)


@settings(max_examples=300, deadline=None)
@given(_DOUBLES)
def test_up_and_down_are_the_neighbouring_doubles(x):
    u, d = R.up(x), R.down(x)
    assert d < x < u
    arr_x = np.array([x, x])
    with np.errstate(over="ignore"):
        arrays = {R.next_up: R.next_up(arr_x), R.next_down: R.next_down(arr_x),
                  "up": R.next_up(x), "down": R.next_down(x)}
    assert R.down(u) == x or x == 0.0  # +-0 step to the same neighbours
    assert R.up(d) == x or x == 0.0
    for fn, ref in ((R.next_up, u), (R.next_down, d)):
        assert arrays[fn].dtype == np.float64 and list(arrays[fn]) == [ref, ref]
    assert float(arrays["up"]) == u and float(arrays["down"]) == d


def test_up_and_down_at_the_ends():
    assert R.up(math.inf) == math.inf and R.down(-math.inf) == -math.inf
    assert R.up(R.FLOAT_MAX) == math.inf and R.down(-R.FLOAT_MAX) == -math.inf
    assert R.up(0.0) == R.ETA == R.up(-0.0) and R.down(0.0) == -R.ETA


def _points(rng: np.random.Generator, k: int, scale: float) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, k) * scale


def _arb(x: float) -> flint.arb:
    return flint.arb(float(x))


def _brackets(lo: float, exact: flint.arb, hi: float) -> bool:
    return bool(_arb(lo) <= exact) and bool(exact <= _arb(hi))


# arguments: ordinary, near zero down to subnormals, large (up to TRIG_MAX), and exp near under- and overflow
_TRIG_ARGS = [0.0, R.ETA, -3 * R.ETA, 2.0**-1030, 1e-300, 1e-8, 0.5, 1.0, 3.141592653589793, 355.0, 1e5, 2.0**19 + 0.3,
              R.TRIG_MAX, -R.TRIG_MAX]
_EXP_ARGS = [-745.0, -744.4, -740.0, -720.0, -708.5, -1.0, 0.0, 1e-20, 1.0, 30.0, 700.0, 709.7]


@pytest.mark.parametrize("name", ["sin", "cos"])
def test_libm_enclosures_bracket_arb_sin_cos(name):
    rng = np.random.default_rng(11)
    xs = np.concatenate([_TRIG_ARGS, _points(rng, 300, 10.0), _points(rng, 100, R.TRIG_MAX),
                         _points(rng, 100, 1e-300)])
    np_v = getattr(np, name)(xs)
    lo, hi = R.widen_lo(np_v), R.widen_hi(np_v)
    for x, a, b, v in zip(xs, lo, hi, np_v):
        exact = getattr(_arb(x), name)()
        assert _brackets(a, exact, b), (name, x)
        m = getattr(math, name)(float(x))
        assert _brackets(R.libm_lo(m), exact, R.libm_hi(m)), (name, x)


@pytest.mark.parametrize("name", ["exp", "tanh", "log"])
def test_libm_enclosures_bracket_arb_exp_tanh_log(name):
    rng = np.random.default_rng(12)
    if name == "log":
        xs = np.concatenate([[R.ETA, 2.0**-1050, 1e-300, 0.5, 1.0, 1.0 + R.ULP, 2.0, 1e300, R.FLOAT_MAX],
                             10.0 ** rng.uniform(-300, 300, 300)])
    else:
        xs = np.concatenate([_EXP_ARGS, _points(rng, 300, 50.0), -rng.uniform(700.0, 745.0, 100)])
    with np.errstate(all="ignore"):
        np_v = getattr(np, name)(xs)
    lo, hi = R.widen_lo(np_v), R.widen_hi(np_v)
    for x, a, b, v in zip(xs, lo, hi, np_v):
        exact = getattr(_arb(x), name)()
        assert _brackets(a, exact, b), (name, x, v)
        m = getattr(math, name)(float(x))
        assert _brackets(R.libm_lo(m), exact, R.libm_hi(m)), (name, x)


def test_libm_enclosures_keep_infinities():
    assert R.libm_hi(math.inf) == math.inf and R.libm_lo(-math.inf) == -math.inf
    assert R.widen_hi(np.array([np.inf]))[0] == np.inf


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 1e60, allow_subnormal=True), st.integers(2, 9))
def test_pow_up_bounds_the_exact_power(x, n):
    with np.errstate(over="ignore"):
        b = float(R.pow_up(np.array([x]), n)[0])
    assert b == math.inf or Fraction(b) >= Fraction(x) ** n


def test_pow_up_at_the_edges():
    with np.errstate(over="ignore"):
        b = R.pow_up(np.array([0.0, R.ETA, 2.0**-540, 1e200, 1.0 + R.ULP]), 2)
    assert b[0] >= 0 and Fraction(b[1]) >= ETA**2 and Fraction(b[2]) >= Fraction(2) ** -1080
    assert b[3] == np.inf and Fraction(b[4]) >= (1 + 2 * U) ** 2


# --------------------------------------------------------------- (c) the enclosures catch a mutated core

class _ProxyModule(types.ModuleType):
    """A stand-in for ``math`` or ``numpy`` with some functions replaced."""

    def __init__(self, base, **replace):
        super().__init__(base.__name__)
        self._base, self._replace = base, replace

    def __getattr__(self, name):
        return self._replace[name] if name in self._replace else getattr(self._base, name)


def _off_by_ulps(fn, ulps: int, scalar: bool):
    """``fn`` made worse by ``ulps`` ulps towards zero, as a libm within assumption 2 may be."""
    def step(v):
        for _ in range(ulps):
            v = np.nextafter(v, 0.0)
        return v

    if scalar:
        return lambda x: float(step(np.float64(fn(x))))
    return lambda x: step(fn(x))


def _exp_sin_model() -> SymbolicModel:
    return SymbolicModel(["x", "y", "z"], ["u"], ["exp(x) + u", "sin(y)", "x*y/10 + x**3 - y/3"], eps=0.0)


def _shield_misses(points: list[tuple[float, float]]) -> int:
    """How many outputs of the scalar and batch enclosures of exp(x), sin(y), x y / 10 + x^3 - y / 3 at the
    points miss the exact value (200-bit balls). The interpreters, whose rounding helpers a test can replace;
    the compiled kernel the shield uses for such a model is checked against arb in test_reach_jit and
    test_shield_pointeval."""
    pe = PointEnclosure(_exp_sin_model(), compiled=False)
    misses = 0
    S = np.array([(x, y, 0.0) for x, y in points])
    A = np.zeros((len(points), 1))
    blo, bhi = pe.batch(S, A)
    for k, (x, y) in enumerate(points):
        lo, hi = pe.enclose_f([x, y, 0.0], [0.0])
        ax, ay = _arb(x), _arb(y)
        for j, exact in enumerate((ax.exp(), ay.sin(), ax * ay / 10 + ax**3 - ay / 3)):
            misses += not _brackets(lo[j], exact, hi[j])
            misses += not _brackets(blo[k, j], exact, bhi[k, j])
    return misses


_RNG = np.random.default_rng(5)
_NORMAL_POINTS = [(float(x), float(y)) for x, y in _RNG.uniform(-3, 3, (40, 2)) / 3]
#: exp(x) subnormal, sin(y) subnormal: the absolute margin TINY is what covers them
_SUBNORMAL_POINTS = [(float(x), float(y)) for x, y in
                     zip(_RNG.uniform(-745.0, -709.0, 40), _RNG.uniform(-1e-310, 1e-310, 40))]


def _use_a_worse_libm(monkeypatch, ulps: int) -> None:
    """Make the shield's libm ``ulps`` ulps worse (within assumption 2's 16 ulps)."""
    fake_math = _ProxyModule(math, exp=_off_by_ulps(math.exp, ulps, True), sin=_off_by_ulps(math.sin, ulps, True))
    fake_np = _ProxyModule(np, exp=_off_by_ulps(np.exp, ulps, False), sin=_off_by_ulps(np.sin, ulps, False))
    monkeypatch.setattr(pointeval, "math", fake_math)
    monkeypatch.setattr(pointeval, "np", fake_np)


def _identity(x):
    return x


def _no_outward_rounding(monkeypatch):
    for name in ("up", "down"):
        monkeypatch.setattr(pointeval, name, _identity)
    for name in ("next_up", "next_down"):
        monkeypatch.setattr(pointeval, name, _identity)
    monkeypatch.setattr(R, "next_up", _identity)
    monkeypatch.setattr(R, "next_down", _identity)
    monkeypatch.setattr(R, "up", _identity)
    monkeypatch.setattr(R, "down", _identity)


#: (name, how many ulps worse the libm is, the points, the mutation of the core)
SHIELD_MUTATIONS = [
    ("LIBM_REL = 0", 8, _NORMAL_POINTS, lambda mp: mp.setattr(R, "LIBM_REL", 0.0)),
    ("TINY = 0", 8, _SUBNORMAL_POINTS, lambda mp: mp.setattr(R, "TINY", 0.0)),
    ("no outward rounding", 0, _NORMAL_POINTS, _no_outward_rounding),
]


@pytest.mark.parametrize("name,ulps,points,mutate", SHIELD_MUTATIONS, ids=[m[0] for m in SHIELD_MUTATIONS])
def test_the_shield_enclosure_catches_a_mutated_core(monkeypatch, name, ulps, points, mutate):
    _use_a_worse_libm(monkeypatch, ulps)
    assert _shield_misses(points) == 0  # sound for a libm within the assumed margin
    mutate(monkeypatch)
    assert _shield_misses(points) > 0, f"mutation {name} went unnoticed"


def _matvec_misses(rng: np.random.Generator) -> int:
    """Misses of interval_matvec / interval_matvec_point against the exact rational product (point boxes)."""
    misses = 0
    for _ in range(60):
        n = int(rng.integers(2, 6))
        T = np.round(rng.uniform(-1, 1, (n, n)) * 2**20) / 2**20
        x = rng.uniform(-1, 1, n) / 3
        lo, hi = coords.interval_matvec(T, np.zeros_like(T), x, x)
        plo, phi = coords.interval_matvec_point(T.tolist(), x.tolist(), x.tolist())
        for i in range(n):
            exact = sum(Fraction(T[i, j]) * Fraction(x[j]) for j in range(n))
            misses += not (Fraction(lo[i]) <= exact <= Fraction(hi[i]))
            misses += not (Fraction(plo[i]) <= exact <= Fraction(phi[i]))
    return misses


def test_the_coordinate_change_catches_a_gamma_of_zero(monkeypatch):
    assert _matvec_misses(np.random.default_rng(2)) == 0
    monkeypatch.setattr(coords, "gamma", lambda m: 0.0)
    monkeypatch.setattr(coords, "up_factor", lambda m: 1.0)
    assert _matvec_misses(np.random.default_rng(2)) > 0


def test_the_inverse_coordinates_enclose_the_exact_inverse():
    c = coords._from_dyadic(np.array([[1.0, 0.3125], [-0.25, 0.75]]) + np.array([[0.0, 2.0**-20], [0.0, 0.0]]))
    M, Mr = c._tinv_enclosure()
    for i in range(2):
        for j in range(2):
            q = c.Tinv_exact[i, j]
            exact = Fraction(int(q.p), int(q.q))
            assert Fraction(M[i, j]) - Fraction(Mr[i, j]) <= exact <= Fraction(M[i, j]) + Fraction(Mr[i, j])


def _spec_misses(text: str, exact) -> int:
    """Points of 300 random point boxes where the spec's box upper bound of g is below the exact g."""
    spec = parse(text, ["x", "y"])
    S = np.random.default_rng(4).uniform(-2, 2, (300, 2)) / 3  # full 53-bit significands (uniform's are 51 bits)
    upper = spec.g_upper(S, S)[:, 0]
    return sum(Fraction(float(u)) < exact(Fraction(x), Fraction(y)) for (x, y), u in zip(S, upper))


#: (the helper of velm.rounding that the spec's compiled bound uses, an atom whose bound is that helper alone,
#: its exact g)
SPEC_MUTATIONS = [
    ("add_up", "x + y <= 0", lambda x, y: x + y),
    ("mul_up", "x*y <= 0", lambda x, y: x * y),
]


@pytest.mark.parametrize("helper,text,exact", SPEC_MUTATIONS, ids=[m[0] for m in SPEC_MUTATIONS])
def test_the_spec_box_bound_catches_a_round_to_nearest_helper(monkeypatch, helper, text, exact):
    assert _spec_misses(text, exact) == 0
    nearest = (lambda a, b: a + b) if helper == "add_up" else (lambda a, b: a * b)
    monkeypatch.setattr(spec_compile, helper, nearest)
    assert _spec_misses(text, exact) > 0, f"a round-to-nearest {helper} went unnoticed"


def test_sympy_constants_in_the_shield_are_enclosed():
    """pi and sqrt(2) come from 60 digits, widened by a double each side."""
    model = SymbolicModel(["x"], ["u"], ["pi*x + sqrt(2) + u"], eps=0.0)
    pe = PointEnclosure(model)
    lo, hi = pe.enclose_f([1.0], [0.0])
    exact = flint.arb.pi() + flint.arb(2).sqrt()
    assert _brackets(lo[0], exact, hi[0]) and hi[0] - lo[0] < 1e-14
