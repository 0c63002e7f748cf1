"""Shared pieces of the fuzz tests: seeded random inputs, mutations, and the property every input must meet.

The property (:func:`check`): the call returns or raises a ``velm.errors`` exception, within the time cap,
and never reaches ``eval``/``exec``/sympy's string parser. Anything else is a crash, reported with the input.
"""

from __future__ import annotations

import builtins
import contextlib
import copy
import math
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import sympy.parsing.sympy_parser as sympy_parser

from velm.errors import VelmError

#: each input must be decided within this many seconds
TIME_CAP = 5.0  # a hang guard, far above any input's time on a loaded machine


@dataclass
class Tally:
    """What a fuzz run saw: inputs tried, accepted, refused with a velm error, and the crashes."""

    inputs: int = 0
    accepted: int = 0
    refused: int = 0
    crashes: list = field(default_factory=list)
    slowest: float = 0.0

    def line(self, what: str) -> str:
        return (f"{what}: {self.inputs} inputs, {self.accepted} accepted, {self.refused} velm errors, "
                f"{len(self.crashes)} crashes, slowest {self.slowest:.2f} s")


class _Forbidden(BaseException):
    """Raised when fuzzed input reaches eval (a BaseException, so that no handler in velm swallows it)."""


class _Timeout(BaseException):
    pass


@contextlib.contextmanager
def no_eval():
    """Make sympy's ``parse_expr`` (where ``sympify`` of a string ends) and ``eval``/``exec`` of text called
    from velm's own code raise while the block runs.

    Module imports keep theirs: sympy imports some modules lazily, and those exec generated code
    (``dataclasses``) or sympify their own constant names.
    """
    saved_eval, saved_exec, saved_parse = builtins.eval, builtins.exec, sympy_parser.parse_expr

    def guard(original):
        def call(source, *args, **kwargs):
            frame = sys._getframe(1)
            caller = frame.f_globals.get("__name__", "")
            if isinstance(source, (str, bytes)) and (caller == "velm" or caller.startswith("velm.")):
                raise _Forbidden(f"{original.__name__} of text reached")
            if not args and not kwargs:  # without namespaces eval/exec use the caller's: pass them on
                return original(source, frame.f_globals, frame.f_locals)
            return original(source, *args, **kwargs)
        return call

    def no_parse(*args, **kwargs):
        frame = sys._getframe(1)
        while frame is not None:  # sympy modules imported lazily sympify their own constants: allowed
            if "importlib._bootstrap" in frame.f_code.co_filename:
                return saved_parse(*args, **kwargs)
            frame = frame.f_back
        raise _Forbidden("sympy parse_expr reached")

    builtins.eval, builtins.exec, sympy_parser.parse_expr = guard(saved_eval), guard(saved_exec), no_parse
    try:
        yield
    finally:
        builtins.eval, builtins.exec, sympy_parser.parse_expr = saved_eval, saved_exec, saved_parse


def _alarm(signum, frame):
    raise _Timeout()


def check(tally: Tally, fn: Callable[[Any], Any], value: Any, *, cap: float = TIME_CAP) -> None:
    """Run ``fn(value)`` once under the property; record the outcome in ``tally``."""
    tally.inputs += 1
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(int(math.ceil(cap * 5)))  # a hang becomes a recorded crash instead of a stuck test
    t0 = time.perf_counter()
    try:
        with no_eval():
            fn(value)
        tally.accepted += 1
    except VelmError:
        tally.refused += 1
    except _Forbidden:
        tally.crashes.append(("eval reached", value))
    except _Timeout:
        tally.crashes.append(("hang", value))
    except Exception as exc:  # noqa: BLE001 - the property: nothing but velm errors
        tally.crashes.append((f"{type(exc).__name__}: {str(exc)[:200]}", value))
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    dt = time.perf_counter() - t0
    tally.slowest = max(tally.slowest, dt)
    if dt > cap:
        tally.crashes.append((f"slow: {dt:.2f} s", value))


def assert_clean(tally: Tally, what: str) -> None:
    print(tally.line(what))
    shown = "\n".join(f"  {why}: {str(v)[:300]!r}" for why, v in tally.crashes[:5])
    assert not tally.crashes, f"{tally.line(what)}\n{shown}"


# ----------------------------------------------------------------------------------- random text
NUMBERS = ["0", "1", "2", "0.5", "1e3", "1e-3", "3.25", "1e308", "1e-320", "1e999", "9" * 30, ".5", "7.", "0.1"]
OPERATORS = ["+", "-", "*", "/", "**", "<=", "<", ">=", ">", "==", "and", "or", "not", ",", "(", ")"]
FUNCTIONS = ["sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "min", "max", "where", "Abs", "foo"]
JUNK = ["^", "&", "|", "!", "=", "!=", "$", "@", "[", "]", "{", "}", "'", '"', "\\", "#", ";", "é", "\x00", "\t",
        "__import__('os')", "lambda", "1j", "0x10", "1_000", "inf", "nan", "pi", "E", "zoo", "oo", "I"]


def random_arith(rng: random.Random, names: list[str], depth: int = 0) -> str:
    """A random arithmetic expression over ``names`` (mostly valid, with the odd unknown name or huge power)."""
    r = rng.random()
    if depth > rng.randint(1, 6) or r < 0.2:
        return rng.choice(names + NUMBERS[:8]) if rng.random() < 0.97 else rng.choice(["zeta", "pi", "1e400"])
    if r < 0.55:
        op = rng.choice(["+", "-", "*", "/", "**"] if rng.random() < 0.9 else ["**"])
        right = random_arith(rng, names, depth + 1) if op != "**" else rng.choice(["2", "3", "0.5", "-1", "9**9**9", "x"])
        return f"({random_arith(rng, names, depth + 1)} {op} {right})"
    if r < 0.7:
        return f"-{random_arith(rng, names, depth + 1)}"
    fn = rng.choice(FUNCTIONS[:-1])
    if fn in ("min", "max"):
        return f"{fn}({random_arith(rng, names, depth + 1)}, {random_arith(rng, names, depth + 1)})"
    if fn == "where":
        return (f"where({random_arith(rng, names, depth + 1)} <= {random_arith(rng, names, depth + 1)}, "
                f"{random_arith(rng, names, depth + 1)}, {random_arith(rng, names, depth + 1)})")
    return f"{fn}({random_arith(rng, names, depth + 1)})"


def random_tokens(rng: random.Random, names: list[str], k: int) -> str:
    pool = names + NUMBERS + OPERATORS + FUNCTIONS + JUNK
    return " ".join(rng.choice(pool) for _ in range(k))


def mutate_text(rng: random.Random, text: str, names: list[str]) -> str:
    """One random edit of ``text``: delete, duplicate, insert tokens, swap, truncate, nest deeply."""
    if not text:
        return random_tokens(rng, names, rng.randint(1, 5))
    i = rng.randrange(len(text))
    j = min(len(text), i + rng.randint(1, 12))
    kind = rng.randrange(8)
    if kind == 0:
        return text[:i] + text[j:]
    if kind == 1:
        return text[:j] + text[i:j] + text[j:]
    if kind == 2:
        return text[:i] + " " + random_tokens(rng, names, rng.randint(1, 4)) + " " + text[i:]
    if kind == 3:
        return text[:i]
    if kind == 4:
        k = rng.choice([3, 70, 300, 3000])
        return "(" * k + text + ")" * k
    if kind == 5:
        return text[:i] + rng.choice(JUNK) + text[i:]
    if kind == 6:
        return text + rng.choice([" and ", " or ", " + ", " * ", "**"]) + text
    return text[:i] + chr(rng.randrange(32, 0x2FF)) + text[j:]


# ------------------------------------------------------------------------------- random structure
def random_value(rng: random.Random, names: list[str]) -> Any:
    """A value of a random type (the retyping mutation)."""
    choices = [
        lambda: rng.randint(-5, 5), lambda: 10**rng.randint(10, 500), lambda: rng.uniform(-10, 10),
        lambda: float("nan"), lambda: float("inf"), lambda: -float("inf"), lambda: True, lambda: None,
        lambda: "", lambda: random_arith(rng, names), lambda: random_tokens(rng, names, 3),
        lambda: [rng.uniform(-1, 1) for _ in range(rng.randint(0, 3))], lambda: {"a": 1},
        lambda: [random_arith(rng, names)], lambda: {rng.choice(names): random_arith(rng, names)},
        lambda: "../escaped", lambda: "x" * 20_000, lambda: [[[[1]]]], lambda: 1e-320,
    ]
    return rng.choice(choices)()


def _paths(d: Any, prefix: tuple = ()) -> list[tuple]:
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            out.append(prefix + (k,))
            out.extend(_paths(v, prefix + (k,)))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.append(prefix + (i,))
            out.extend(_paths(v, prefix + (i,)))
    return out


def mutate_data(rng: random.Random, data: Any, names: list[str], edits: int = 1) -> Any:
    """``edits`` random structural edits of plain data: delete, duplicate, retype, splice into strings, swap."""
    data = copy.deepcopy(data)
    for _ in range(edits):
        paths = _paths(data)
        if not paths:
            return random_value(rng, names)
        path = rng.choice(paths)
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        value = parent[key]
        if isinstance(value, (int, float)) and not isinstance(value, bool) and rng.random() < 0.4:
            # a mild edit, so that many mutants stay valid and reach the later checks
            parent[key] = value * rng.choice([2, -1, 10, 0]) if isinstance(value, int) else value * rng.choice(
                [0.5, 2.0, -1.0, 1.1, 10.0, 0.0])
            continue
        kind = rng.randrange(6)
        if kind == 0:
            del parent[key]
        elif kind == 1:
            if isinstance(parent, dict):
                parent[rng.choice([f"{key}_2", "extra", 7, rng.choice(names)])] = copy.deepcopy(parent[key])
            else:
                parent.append(copy.deepcopy(parent[key]))
        elif kind == 2:
            parent[key] = random_value(rng, names)
        elif kind == 3 and isinstance(parent[key], str):
            parent[key] = mutate_text(rng, parent[key], names)
        elif kind == 4:
            other = rng.choice(paths)
            holder = data
            for k in other[:-1]:
                holder = holder[k]
            with contextlib.suppress(KeyError, IndexError, TypeError):
                parent[key], holder[other[-1]] = copy.deepcopy(holder[other[-1]]), copy.deepcopy(parent[key])
        else:
            parent[key] = random_arith(rng, names)
    return data


def mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    """Byte-level damage of a file: flips, truncation, line deletion or duplication, binary junk."""
    if not data:
        return bytes(rng.randrange(256) for _ in range(8))
    kind = rng.randrange(5)
    i = rng.randrange(len(data))
    if kind == 0:
        return data[:i] + bytes([rng.randrange(256)]) + data[i + 1:]
    if kind == 1:
        return data[:i]
    lines = data.split(b"\n")
    k = rng.randrange(len(lines))
    if kind == 2:
        del lines[k]
    elif kind == 3:
        lines.insert(k, lines[k])
    else:
        lines.insert(k, bytes(rng.randrange(256) for _ in range(rng.randint(1, 20))))
    return b"\n".join(lines)
