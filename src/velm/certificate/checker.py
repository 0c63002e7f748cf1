"""The independent certificate checker: re-proves every claim of a certificate file (docs/certificates.md).

Trusted base (what a reader must trust for a "proved" answer): CPython's ``json``, ``fractions`` and ``ast``
(the parser only; nothing is evaluated), ``float.fromhex``; python-flint's arb arithmetic (rigorous balls,
used here at ``PRECISION`` bits with interval endpoints taken as the balls' exact lower/upper bounds); and the
three files of this checker: :mod:`velm.certificate.arith` (interval and slope rules), :mod:`velm.certificate.parse`
(the whitelist reading of the text) and this one. It shares no code with velm.reach, velm.interval, velm.shield,
velm.rounding or their compiled kernels, and imports no other part of velm than velm.errors.

How each claim is re-proved (the claims are listed in :data:`velm.certificate.schema.CLAIMS`):

- ``model`` (where the learner recorded its held-out statistics): eps_k >= the recorded largest held-out
  residual, and delta_M, confidence agree with N, beta (the residuals themselves are the learner's record).
- ``inverse``: T T^-1 = I in exact rationals (T has double entries, T^-1 rational ones).
- ``initial``: the interval product T X_0 (exact range of a linear map of a box, rounded outward) lies in B_0.
- ``step i``: over the box Z = B_i, with x = T^-1 z and a = clip(K_i z + b_i, low, high), the expressions f are
  evaluated in the slope arithmetic of :mod:`velm.certificate.arith` (natural interval enclosure intersected
  with the centred form at the box's midpoint); T f + T [-eps, eps] (and, for T = I, the state clip) must lie
  in B_{i+1}. Where it does not, the box is bisected and each half is checked, down to ``max_depth``
  bisections and at most ``max_boxes`` boxes per claim. The side cut is the one that adds most to the
  centred form's width of the first output that is not inside (width of its slope times the side's width);
  without a slope, the widest side relative to B_i.
  The choice of side only decides how fast the check ends, never what it proves.
- ``loop`` (a looped tube, one with a ``wrap`` index w): the same as a step claim over Z = B_H with the gain of
  step H-1, into B_w.
- ``clip i`` (transformed coordinates with a state clip): T^-1 B_i lies in the clip box, i = 1..H.
- ``safe i``: the formula, read three-valued over the box T^-1 Z (true at every point, at none, undecided),
  is true for Z = B_i, i = 1..H, with the same bisection when undecided.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Callable

from flint import arb, ctx

from velm.certificate.arith import ONE, ZERO, Iv, NotBounded, Slope, iv_of_fraction, iv_point
from velm.certificate.parse import ParseError, parse_expr, parse_formula, truth, value
from velm.certificate.schema import CLAIMS, FORMAT, CertificateError

__all__ = ["check", "CheckResult", "PRECISION", "MAX_DEPTH", "MAX_BOXES"]

PRECISION = 128     # bits of the arb arithmetic (at least)
MAX_DEPTH = 60      # bisections of one box
MAX_BOXES = 20_000  # boxes evaluated for one claim


@dataclass
class CheckResult:
    """``ok`` when every claim was re-proved; else ``claim`` names the first one that was not (``message``:
    why, with numbers). ``boxes``: boxes evaluated in all; ``seconds``: the checker's wall time."""

    ok: bool
    claim: str | None
    message: str
    boxes: int
    seconds: float

    def __bool__(self) -> bool:
        return self.ok


def check(source: str | Path | dict, *, max_depth: int = MAX_DEPTH, max_boxes: int = MAX_BOXES) -> CheckResult:
    """Re-prove every claim of the certificate at ``source`` (a path or its parsed JSON object)."""
    t0 = time.perf_counter()
    old = ctx.prec
    ctx.prec = max(PRECISION, old)
    try:
        cert = _Certificate(_load(source))
        prover = _Prover(cert, max_depth, max_boxes)
        failure = prover.run()
    except RecursionError:
        raise CertificateError("an expression or the file is nested too deeply to be read") from None
    finally:
        ctx.prec = old
    seconds = time.perf_counter() - t0
    if failure is None:
        return CheckResult(True, None, f"all claims re-proved ({cert.H} steps, {prover.boxes} boxes)",
                           prover.boxes, seconds)
    claim, why = failure
    return CheckResult(False, claim, f"claim {claim!r} not re-proved: {why}", prover.boxes, seconds)


# ---------------------------------------------------------------------------------------------- reading

def _load(source: Any) -> dict:
    if isinstance(source, dict):
        return source
    try:
        data = json.loads(Path(source).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CertificateError(f"{source}: cannot read the certificate: {exc}") from None
    if not isinstance(data, dict):
        raise CertificateError(f"{source}: a certificate is a JSON object")
    return data


def _num(x: Any, what: str, infinite: bool = False) -> float:
    """A double written by ``float.hex`` (``inf``/``-inf`` where ``infinite``)."""
    try:
        if x.strip().lower().lstrip("+-") not in ("inf", "infinity") and "0x" not in x.lower():
            raise ValueError(x)         # float.fromhex would read a decimal such as '0.1' as hex digits
        v = float.fromhex(x)
    except (AttributeError, TypeError, ValueError):
        raise CertificateError(f"{what}: expected a hex float such as '0x1.8p+1', got {x!r}") from None
    if math.isnan(v) or (math.isinf(v) and not infinite):
        raise CertificateError(f"{what}: {x!r} is not a finite number")
    return v


def _array(x: Any, shape: tuple, what: str, read: Callable) -> list:
    if not shape:
        return read(x, what)
    if not isinstance(x, list) or len(x) != shape[0]:
        raise CertificateError(f"{what}: expected a list of {shape[0]}, got {str(x)[:60]}")
    return [_array(v, shape[1:], f"{what}[{i}]", read) for i, v in enumerate(x)]


class _Certificate:
    """The fields of a certificate, checked for shape and read exactly (numbers as exact arbs)."""

    def __init__(self, d: dict):
        if d.get("format") != FORMAT:
            raise CertificateError(f"not a certificate of format {FORMAT!r} (format {d.get('format')!r})")
        try:
            self._read(d)
        except (KeyError, TypeError, AttributeError) as exc:
            raise CertificateError(f"a certificate field is missing or malformed: {exc!r}") from None
        except ParseError as exc:
            raise CertificateError(f"cannot read an expression: {exc}") from None

    def _read(self, d: dict) -> None:
        self.states, self.actions = list(d["state_names"]), list(d["action_names"])
        n, m, H = len(self.states), len(self.actions), d["horizon"]
        if not (isinstance(H, int) and H >= 1 and n >= 1 and m >= 1):
            raise CertificateError("need a positive horizon and at least one state and one action")
        names = self.states + self.actions
        if len(set(names)) != n + m or not all(isinstance(v, str) for v in names):
            raise CertificateError("the state and action names must be distinct strings")
        self.n, self.m, self.H = n, m, H
        act = d["action_box"]
        self.low = _array(act["low"], (m,), "action_box.low", lambda x, w: _num(x, w, infinite=True))
        self.high = _array(act["high"], (m,), "action_box.high", lambda x, w: _num(x, w, infinite=True))
        clip = d["state_clip"]
        self.clip = None if clip is None else [Iv(arb(lo), arb(hi)) for lo, hi in zip(
            _array(clip["low"], (n,), "state_clip.low", _num), _array(clip["high"], (n,), "state_clip.high", _num))]
        self.init = self._boxes(d["initial_box"], (n, 2), "initial_box")
        model = d["model"]
        names = set(self.states) | set(self.actions)
        self.exprs = [parse_expr(t, names) for t in _array(model["expressions"], (n,), "model.expressions",
                                                             lambda x, w: x)]
        self.eps = _array(model["eps"], (n,), "model.eps", _num)
        if any(e < 0 for e in self.eps):
            raise CertificateError("model.eps must be non-negative")
        self.delta = None if model["delta"] is None else _num(model["delta"], "model.delta")
        self.confidence = None if model["confidence"] is None else _num(model["confidence"], "model.confidence")
        ev = model.get("evidence")
        self.evidence = None if ev is None else (ev["held_out"], _num(ev["beta"], "model.evidence.beta"),
                                                 _array(ev["max_residual"], (n,), "model.evidence.max_residual", _num))
        if self.evidence is not None and not (isinstance(self.evidence[0], int) and self.evidence[0] >= 1
                                              and 0 < self.evidence[1] < 1 and self.delta is not None):
            raise CertificateError("model.evidence needs held_out >= 1, 0 < beta < 1 and a delta")
        self.formula_text = d["safety_formula"]
        self.formula = parse_formula(self.formula_text, set(self.states))
        co = d["coordinates"]
        self.identity = co["identity"] is True
        self.T = _array(co["T"], (n, n), "coordinates.T", _num)
        self.Tinv = _array(co["T_inverse"], (n, n), "coordinates.T_inverse", _fraction)
        c = d["controller"]
        self.K = _array(c["K"], (H, m, n), "controller.K", _num)
        self.b = _array(c["b"], (H, m), "controller.b", _num)
        self.boxes = self._boxes(d["boxes"], (H + 1, n, 2), "boxes")
        self.wrap = d.get("wrap")
        if self.wrap is not None and not (isinstance(self.wrap, int) and not isinstance(self.wrap, bool)
                                          and 1 <= self.wrap <= H):
            raise CertificateError(f"wrap must be null or a box index 1..{H}, got {self.wrap!r}")
        expected = {"inverse", "initial", "step", "safe"} | ({"clip"} if self.clip and not self.identity else set()) \
            | ({"model"} if self.evidence is not None else set()) | ({"loop"} if self.wrap is not None else set())
        listed = {c.get("id") for c in d["claims"]}
        if listed != expected:
            raise CertificateError(f"the certificate lists the claims {sorted(map(str, listed))}; one with "
                                   f"these coordinates and clip makes exactly {sorted(expected)}")

    @staticmethod
    def _boxes(x: Any, shape: tuple, what: str):
        raw = _array(x, shape, what, _num)

        def build(v):
            if isinstance(v[0], float):
                if not v[0] <= v[1]:
                    raise CertificateError(f"{what}: an interval with lo > hi: {v}")
                return Iv(arb(v[0]), arb(v[1]))
            return [build(w) for w in v]
        return build(raw)


def _fraction(x: Any, what: str) -> Fraction:
    if not isinstance(x, str):
        raise CertificateError(f"{what}: expected a rational 'p/q', got {x!r}")
    try:
        return Fraction(x)
    except (ValueError, ZeroDivisionError):
        raise CertificateError(f"{what}: {x!r} is not a rational 'p/q'") from None


# ---------------------------------------------------------------------------------------------- proving

def _matvec(M: list[list[Iv]], X: list[Iv]) -> list[Iv]:
    out = []
    for row in M:
        acc = ZERO
        for mij, xj in zip(row, X):
            acc = acc + mij * xj
        out.append(acc)
    return out


def _show(x: arb) -> str:
    return repr(float(x))


class _Prover:
    def __init__(self, cert: _Certificate, max_depth: int, max_boxes: int):
        self.c, self.max_depth, self.max_boxes = cert, max_depth, max_boxes
        n = cert.n
        self.T = [[iv_point(arb(t)) for t in row] for row in cert.T]
        self.Tinv = [[iv_of_fraction(q) for q in row] for row in cert.Tinv]
        self.coord_names = cert.states if cert.identity else [f"z{k}" for k in range(n)]
        self.units = [tuple(ONE if k == j else ZERO for k in range(n)) for j in range(n)]
        # T [-eps, eps]: each row a sum of independent terms, the exact range rounded outward
        self.noise = _matvec(self.T, [Iv(arb(-e), arb(e)) for e in cert.eps])
        self.boxes = 0

    def run(self) -> tuple[str, str] | None:
        c = self.c
        for claim, why in self.model_claim():
            return claim, why
        for claim, why in self.inverse():
            return claim, why
        for claim, why in self.initial():
            return claim, why
        for i in range(c.H):
            why = self.prove(c.boxes[i], lambda Z, i=i: self.step(Z, i))
            if why:
                return f"step {i}", f"F(B_{i}, pi(., {i})) + [-eps, eps] is not inside B_{i + 1}: {why}"
        if c.wrap is not None:
            why = self.prove(c.boxes[c.H], lambda Z: self.step(Z, c.H - 1, c.wrap))
            if why:
                return "loop", (f"F(B_{c.H}, pi(., {c.H - 1})) + [-eps, eps] is not inside B_{c.wrap} (the tube's "
                                f"wrap): {why}")
        for i in range(1, c.H + 1):
            if c.clip is not None and not c.identity:
                X = _matvec(self.Tinv, c.boxes[i])
                for k, (x, cl) in enumerate(zip(X, c.clip)):
                    if not x.inside(cl):
                        return f"clip {i}", (f"{c.states[k]} on T^-1 B_{i} is within [{_show(x.lo)}, {_show(x.hi)}], "
                                             f"not inside the clip [{_show(cl.lo)}, {_show(cl.hi)}]")
            why = self.prove(c.boxes[i], self.safe)
            if why:
                return f"safe {i}", f"the formula {c.formula_text!r} is not proved on B_{i}: {why}"
        return None

    def model_claim(self):
        c = self.c
        if c.evidence is None:
            return
        N, beta, residual = c.evidence
        for k, (e, r) in enumerate(zip(c.eps, residual)):
            if not e >= r:
                yield "model", f"eps of {c.states[k]} is {e!r}, below the largest held-out residual {r!r}"
                return
        delta = arb(c.n) * (arb(c.n) / arb(beta)).log() / N
        delta = arb(1) if delta >= 1 else delta
        if not abs(arb(c.delta) - delta) <= delta * arb(10) ** -12:
            yield "model", f"delta_M is {c.delta!r}, min(1, n ln(n / beta) / N) is {_show(delta.mid())} (N = {N})"
        elif c.confidence is None or not abs(arb(c.confidence) - (1 - arb(beta))) <= arb(10) ** -12:
            yield "model", f"confidence is {c.confidence!r}, 1 - beta is {_show((1 - arb(beta)).mid())}"

    def inverse(self):
        c = self.c
        n = c.n
        Tq = [[Fraction(t) for t in row] for row in c.T]
        for i in range(n):
            for j in range(n):
                s = sum(Tq[i][k] * c.Tinv[k][j] for k in range(n))
                if s != (1 if i == j else 0) or (c.identity and Tq[i][j] != (1 if i == j else 0)):
                    yield "inverse", f"(T T_inverse)[{i}][{j}] = {s}" + (" (identity T expected)" if c.identity else "")
                    return

    def initial(self):
        c = self.c
        TX = c.init if c.identity else _matvec(self.T, c.init)
        for k, (x, b) in enumerate(zip(TX, c.boxes[0])):
            if not x.inside(b):
                yield "initial", (f"{self.coord_names[k]}: T X_0 spans [{_show(x.lo)}, {_show(x.hi)}], B_0 is "
                                  f"[{_show(b.lo)}, {_show(b.hi)}]")
                return

    def prove(self, root: list[Iv], test: Callable[[list[Iv]], "str | tuple[str, list[float]] | None"]
              ) -> str | None:
        """None when ``test`` holds on ``root`` or on the boxes of a bisection of it. ``test`` returns None
        (proved), a reason, or a reason and a weight per side (the side of largest weight is cut)."""
        widths = [float(z.hi - z.lo) for z in root]
        stack, evaluated = [(root, 0)], 0
        while stack:
            Z, depth = stack.pop()
            evaluated += 1
            self.boxes += 1
            try:
                why = test(Z)
            except NotBounded as exc:
                why = str(exc)
            if why is None:
                continue
            why, weights = why if isinstance(why, tuple) else (why, None)
            rel = [float(z.hi - z.lo) / w if w > 0 else 0.0 for z, w in zip(Z, widths)]
            if weights is None or not any(w > 0 for w, r in zip(weights, rel) if r > 0):
                weights = rel
            j = max((k for k in range(len(Z)) if rel[k] > 0), key=weights.__getitem__, default=0)
            if depth >= self.max_depth or evaluated + len(stack) >= self.max_boxes or rel[j] == 0.0:
                return f"{why} (on a box after {depth} bisections, {evaluated} boxes evaluated)"
            mid = ((Z[j].lo + Z[j].hi) / 2).mid()
            for half in (Iv(Z[j].lo, mid), Iv(mid, Z[j].hi)):
                stack.append((Z[:j] + [half] + Z[j + 1:], depth + 1))
        return None

    def step(self, Z: list[Iv], i: int, target: int | None = None) -> tuple[str, list[float] | None] | None:
        """None when F(Z, pi(., i)) + [-eps, eps] lies in B_target (default B_{i+1}), else a reason and weights."""
        c = self.c
        target = i + 1 if target is None else target
        centre = [((z.lo + z.hi) / 2).mid() for z in Z]
        zs = [Slope(z, iv_point(m), u) for z, m, u in zip(Z, centre, self.units)]
        xs = zs if c.identity else [_linear(row, zs) for row in self.Tinv]
        env = dict(zip(c.states, xs))
        for k, name in enumerate(c.actions):
            a = _linear([iv_point(arb(g)) for g in c.K[i][k]], zs) + Slope.const(iv_point(arb(c.b[i][k])))
            if c.low[k] != -math.inf:
                a = a.maximum(Slope.const(iv_point(arb(c.low[k]))))
            if c.high[k] != math.inf:
                a = a.minimum(Slope.const(iv_point(arb(c.high[k]))))
            env[name] = a
        fs = [value(e, env) for e in c.exprs]
        ys = fs if c.identity else [_linear(row, fs) for row in self.T]
        nxt = c.boxes[target]
        for k, (y, noise, b) in enumerate(zip(ys, self.noise, nxt)):
            out = y.enclosure(Z, centre) + noise
            if c.identity and c.clip is not None:
                lo, hi = c.clip[k].lo, c.clip[k].hi
                out = Iv(max(min(out.lo, hi), lo), max(min(out.hi, hi), lo))
            if not out.inside(b):
                return (f"{self.coord_names[k]} reaches [{_show(out.lo)}, {_show(out.hi)}], B_{target} is "
                        f"[{_show(b.lo)}, {_show(b.hi)}]"), y.excess_weights(Z)
        return None

    def safe(self, Z: list[Iv]) -> str | None:
        c = self.c
        X = Z if c.identity else _matvec(self.Tinv, Z)
        verdict = truth(c.formula, {name: Slope.const(x) for name, x in zip(c.states, X)})
        if verdict is True:
            return None
        return "it fails at every point of a box" if verdict is False else "undecided on a box"


def _linear(row: list[Iv], vs: list[Slope]) -> Slope:
    acc = None
    for coef, v in zip(row, vs):
        if coef.lo == 0 and coef.hi == 0:
            continue
        term = Slope.const(coef) * v
        acc = term if acc is None else acc + term
    return acc if acc is not None else Slope.const(ZERO)

