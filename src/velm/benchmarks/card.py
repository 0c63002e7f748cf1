"""Benchmark cards: a benchmark as data (YAML, TOML or JSON), validated strictly.

A card gives the state and action names, the action box, dt, the horizon, the initial box, the dynamics as
expression strings in update form (``theta: theta + dt*omega``), optional named constants and intermediate
definitions, optional noise variables, the safety formula, the reward expression, optional state clipping and
optional sticky per-episode flags. See ``docs/cards.md`` for the format.

Expression contexts:

- ``define`` and ``dynamics``: the current state s_t, the action a_t, noise variables, constants, ``dt`` and
  earlier definitions.
- ``reward``: the successor state s_{t+1} by its plain names (after state clipping), the current state as
  ``prev_<name>``, the action, ``cost`` (1.0 iff s_{t+1} violates the formula), the flags (1.0 / 0.0),
  constants, ``dt``, and the definitions (evaluated at s_t, a_t).
- ``flags``: conditions over the successor state; a flag is 0 at reset and becomes 1 for the rest of the episode
  from the first successor state where its condition holds (it is updated before the reward is computed).
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import sympy
import yaml

from velm.datafile import existing_file, parse_data, read_text_file
from velm.errors import CardError, ExpressionError, SpecError
from velm.expr import check_finite, parse_arith, symbol

__all__ = ["Card", "NoiseSpec", "load_card", "card_from_dict", "ENV_REWARD"]

_FIELDS = {
    "name", "description", "state", "action", "dt", "horizon", "initial", "constants", "define", "noise",
    "dynamics", "safe", "reward", "state_clip", "flags", "allow_unsafe_initial",
}
_REQUIRED = ["name", "state", "action", "horizon", "initial", "safe", "reward"]
#: the reward field value of a problem card whose reward is the environment's own
ENV_REWARD = "env"
_RESERVED = {"dt", "cost", "t", "pi", "E", "where", "and", "or", "not"}

#: the longest horizon a card may ask for (steps per episode)
MAX_HORIZON = 100_000
#: the longest expression text of one field (characters)
MAX_EXPRESSION_LENGTH = 10_000
#: the most state and action variables, and the most entries of constants, define, noise and flags
MAX_VARIABLES = 64
MAX_ENTRIES = 256
#: card names become run-directory names: letters, digits, '_' and '-' (not first), at most 64 characters
_CARD_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,63}\Z")
#: the initial box's corners are all checked against the formula up to this many state variables
_MAX_CORNER_DIMENSION = 10


@dataclass(frozen=True)
class NoiseSpec:
    """A noise variable drawn afresh at every step: ``normal`` (std = scale) or ``uniform`` in [-scale, scale]."""

    kind: str
    scale: float


@dataclass(frozen=True)
class Card:
    """A validated benchmark: everything an environment and a verification problem need."""

    name: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    dt: float | None
    horizon: int
    init_low: np.ndarray
    init_high: np.ndarray
    dynamics: tuple[str, ...]
    spec: str
    reward: str
    description: str = ""
    constants: Mapping[str, float] = field(default_factory=dict)
    define: Mapping[str, str] = field(default_factory=dict)
    noise: Mapping[str, NoiseSpec] = field(default_factory=dict)
    state_clip_low: np.ndarray | None = None
    state_clip_high: np.ndarray | None = None
    flags: Mapping[str, str] = field(default_factory=dict)
    allow_unsafe_initial: bool = False
    source: str | None = None

    # ------------------------------------------------------------------ derived objects
    @property
    def n_state(self) -> int:
        return len(self.state_names)

    @property
    def n_action(self) -> int:
        return len(self.action_names)

    @property
    def init_box(self) -> np.ndarray:
        """The initial box as an (n, 2) array."""
        return np.stack([self.init_low, self.init_high], axis=1)

    @property
    def has_dynamics(self) -> bool:
        """False for a problem card: the dynamics are unknown and the transitions come from an environment."""
        return bool(self.dynamics)

    @property
    def env_reward(self) -> bool:
        """True when the reward is the environment's own (``reward: env``, problem cards only)."""
        return self.reward.strip() == ENV_REWARD

    def _dt(self) -> list[str]:
        return [] if self.dt is None else ["dt"]

    def _constant_map(self) -> dict[sympy.Symbol, sympy.Expr]:
        consts = {} if self.dt is None else {symbol("dt"): _exact(self.dt)}
        consts.update({symbol(k): _exact(v) for k, v in self.constants.items()})
        return consts

    def definition_exprs(self) -> dict[str, sympy.Expr]:
        """The ``define`` entries as sympy over state, action and noise symbols (constants substituted)."""
        names = [*self.state_names, *self.action_names, *self.noise, *self.constants, *self._dt()]
        consts = self._constant_map()
        out: dict[str, sympy.Expr] = {}
        for key, text in self.define.items():
            e = _parse_field(text, [*names, *out], f"define.{key}", self.source)
            e = _substitute(e, [consts, {symbol(k): v for k, v in out.items()}], f"define.{key}", self.source)
            out[key] = _finite(e, f"define.{key}", self.source)
        return out

    def dynamics_exprs(self) -> tuple[sympy.Expr, ...]:
        """Next-state expressions over state, action and noise symbols, with constants and definitions inlined."""
        if not self.has_dynamics:
            raise CardError("this is a problem card without dynamics: its transitions come from an environment "
                            "(velm.train(env, problem=card), velm train --env module:make_env --problem FILE)",
                            "dynamics", self.source)
        names = [*self.state_names, *self.action_names, *self.noise, *self.constants, *self._dt(), *self.define]
        consts = self._constant_map()
        defs = {symbol(k): v for k, v in self.definition_exprs().items()}
        exprs = []
        for s, text in zip(self.state_names, self.dynamics):
            e = _parse_field(text, names, f"dynamics.{s}", self.source)
            e = _substitute(e, [consts, defs], f"dynamics.{s}", self.source)
            exprs.append(_finite(e, f"dynamics.{s}", self.source))
        return tuple(exprs)

    def reward_expr(self) -> sympy.Expr:
        """The reward over successor names, ``prev_`` names, actions, ``cost`` and the flags."""
        prev = {symbol(s): symbol(f"prev_{s}") for s in self.state_names}
        names = [
            *self.state_names, *(f"prev_{s}" for s in self.state_names), *self.action_names, "cost",
            *self.flags, *self.constants, *self._dt(), *self.define,
        ]
        if self.env_reward:
            raise CardError("the reward is the environment's own (reward: env): it has no expression; velm learns "
                            "it from the real transitions (velm.model.reward)", "reward", self.source)
        e = _parse_field(self.reward, names, "reward", self.source)
        defs = {symbol(k): v.xreplace(prev) for k, v in self.definition_exprs().items()}
        return _finite(_substitute(e, [self._constant_map(), defs], "reward", self.source), "reward", self.source)

    def flag_exprs(self) -> dict[str, sympy.Expr]:
        """Each flag's condition as a 0/1 sympy Piecewise over the successor state."""
        names = [*self.state_names, *self.constants, *self._dt()]
        out = {}
        for key, text in self.flags.items():
            e = _parse_field(f"where({text}, 1, 0)", names, f"flags.{key}", self.source)
            e = _substitute(e, [self._constant_map()], f"flags.{key}", self.source)
            out[key] = _finite(e, f"flags.{key}", self.source)
        return out

    def spec_obj(self):
        """The safety formula as a :class:`velm.spec.Spec` over the state names."""
        from velm.spec import parse as parse_spec

        try:
            return parse_spec(self.spec, list(self.state_names))
        except SpecError as exc:
            raise CardError(str(exc), "safe", self.source) from exc

    def true_model(self, eps: Any = 0.0):
        """The card's dynamics as a :class:`velm.model.SymbolicModel` with every noise variable set to 0."""
        from velm.model.symbolic import SymbolicModel

        zero = {symbol(k): sympy.Integer(0) for k in self.noise}
        exprs = [_substitute(e, [zero], f"dynamics.{s} (noise set to 0)", self.source)
                 for s, e in zip(self.state_names, self.dynamics_exprs())]
        return SymbolicModel(self.state_names, self.action_names, exprs, eps, meta={"source": f"card:{self.name}"})

    def make_reward(self):
        """A vectorised reward function with per-episode flag state (see :class:`RewardFunction`)."""
        from velm.benchmarks.compiled import RewardFunction

        return RewardFunction(self)

    def with_overrides(self, **overrides: Any) -> "Card":
        """A copy with some fields replaced (``horizon=50``, ``dt=0.01``, ``initial={...}``, ``spec=...``),
        validated again."""
        d = self.to_dict()
        aliases = {"spec": "safe"}
        for k, v in overrides.items():
            key = aliases.get(k, k)
            if key not in _FIELDS:
                raise CardError(f"unknown override {k!r}; known: {', '.join(sorted(_FIELDS | {'spec'}))}")
            if key == "initial" and isinstance(v, Mapping):
                merged = dict(d["initial"])
                merged.update(v)
                v = merged
            d[key] = v
        return card_from_dict(d, source=self.source)

    def to_dict(self) -> dict:
        """The card as plain data (what a YAML card holds)."""
        d: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "state": list(self.state_names),
            "action": {
                "names": list(self.action_names),
                "low": self.action_low.tolist(),
                "high": self.action_high.tolist(),
            },
            "dt": self.dt,  # dropped below for a problem card without dt
            "horizon": self.horizon,
            "initial": {s: [float(lo), float(hi)] for s, lo, hi in zip(self.state_names, self.init_low, self.init_high)},
            "dynamics": dict(zip(self.state_names, self.dynamics)),  # dropped below for a problem card
            "safe": self.spec,
            "reward": self.reward,
        }
        if self.constants:
            d["constants"] = dict(self.constants)
        if self.define:
            d["define"] = dict(self.define)
        if self.noise:
            d["noise"] = {k: {"kind": v.kind, "scale": v.scale} for k, v in self.noise.items()}
        if self.state_clip_low is not None:
            d["state_clip"] = {"low": self.state_clip_low.tolist(), "high": self.state_clip_high.tolist()}
        if self.flags:
            d["flags"] = dict(self.flags)
        if not self.has_dynamics:
            del d["dynamics"]
        if self.dt is None:
            del d["dt"]
        if self.allow_unsafe_initial:
            d["allow_unsafe_initial"] = True
        return d

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


# ---------------------------------------------------------------------------------------- loading
def _exact(x: float) -> sympy.Expr:
    """A card number as the exact rational of its shortest decimal (0.02 means 1/50, not the double)."""
    if isinstance(x, int):
        return sympy.Integer(x)
    f = Fraction(repr(float(x)))
    return sympy.Rational(f.numerator, f.denominator)


def _parse_field(text: Any, names: Sequence[str], where: str, source: str | None) -> sympy.Expr:
    text = _expression_text(text, where, source)
    try:
        return parse_arith(text, names)
    except ExpressionError as exc:
        raise CardError(str(exc), where, source) from exc


def _expression_text(text: Any, where: str, source: str | None) -> str:
    """The text of an expression field (a number is its decimal text), at most MAX_EXPRESSION_LENGTH long."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        text = repr(_number(text, where, source))
    if not isinstance(text, str):
        raise CardError(f"expected an expression string, got {type(text).__name__}", where, source)
    if len(text) > MAX_EXPRESSION_LENGTH:
        raise CardError(f"the expression is too long ({len(text)} characters, at most {MAX_EXPRESSION_LENGTH})",
                        where, source)
    return text


def _substitute(e: sympy.Expr, mappings: Sequence[Mapping], where: str, source: str | None) -> sympy.Expr:
    """``e`` with the constants and definitions substituted; sympy evaluating the result may refuse it
    (``min`` of a now complex constant) or recurse without end on huge constants: a CardError then."""
    try:
        for mapping in mappings:
            e = e.xreplace(mapping)
        return e
    except (ValueError, TypeError, ArithmeticError) as exc:
        raise CardError(f"with the constants substituted the expression cannot be formed: {str(exc)[:200]}",
                        where, source) from None
    except RecursionError:
        raise CardError("with the constants substituted sympy cannot decide the expression's constants "
                        "(a function of a huge constant?)", where, source) from None


def _finite(e: sympy.Expr, where: str, source: str | None) -> sympy.Expr:
    """``e`` once every constant is substituted: refuse zoo (a constant division by zero), inf, nan, complex."""
    try:
        check_finite(e, "the expression (with the constants substituted)")
    except ExpressionError as exc:
        raise CardError(str(exc), where, source) from exc
    return e


def _number(v: Any, where: str, source: str | None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CardError(f"expected a number, got {_short(v)}", where, source)
    try:
        finite = math.isfinite(v)
    except OverflowError:  # an int beyond the double range
        finite = False
    if not finite:
        raise CardError(f"expected a finite number (within the double range), got {_short(v)}", where, source)
    return v


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _names(v: Any, where: str, source: str | None, most: int = MAX_VARIABLES) -> tuple[str, ...]:
    if not isinstance(v, list) or not v:
        raise CardError("expected a non-empty list of names", where, source)
    if len(v) > most:
        raise CardError(f"at most {most} names, got {len(v)}", where, source)
    out = []
    for i, n in enumerate(v):
        if not isinstance(n, str) or not n.isidentifier() or n in _RESERVED or n.startswith("prev_"):
            raise CardError(
                f"item {i}: {_short(n)} is not a usable name (identifiers only; not reserved: "
                f"{', '.join(sorted(_RESERVED))}; not starting with 'prev_')",
                where, source,
            )
        out.append(n)
    if len(set(out)) != len(out):
        raise CardError(f"names repeat: {out}", where, source)
    return tuple(out)


def _bounds_vector(v: Any, n: int, where: str, source: str | None) -> np.ndarray:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return np.full(n, _number(v, where, source), dtype=float)
    if not isinstance(v, list) or len(v) != n:
        raise CardError(f"expected a number or a list of {n} numbers, got {_short(v)}", where, source)
    return np.array([_number(x, f"{where}[{i}]", source) for i, x in enumerate(v)], dtype=float)


def _mapping(raw: Mapping, key: str, source: str | None, required: bool = False) -> dict:
    v = raw.get(key, None)
    if v is None:
        if required:
            raise CardError("is required", key, source)
        return {}
    if not isinstance(v, Mapping):
        raise CardError(f"expected a mapping, got {type(v).__name__}", key, source)
    if len(v) > MAX_ENTRIES:
        raise CardError(f"at most {MAX_ENTRIES} entries, got {len(v)}", key, source)
    return dict(v)


def card_from_dict(raw: Mapping[str, Any], source: str | None = None) -> Card:
    """Validate plain data (as read from a card file) into a :class:`Card`. Every problem is a CardError naming
    the field."""
    if not isinstance(raw, Mapping):
        raise CardError("a card must be a mapping of fields", None, source)
    unknown = sorted(str(k) for k in set(raw) - _FIELDS)
    if unknown:
        raise CardError(f"unknown field(s) {', '.join(unknown)}; known fields: {', '.join(sorted(_FIELDS))}",
                        None, source)
    for key in _REQUIRED:
        if key not in raw or raw[key] is None:
            raise CardError("is required", key, source)

    name = raw["name"]
    if not isinstance(name, str) or not _CARD_NAME.match(name.strip()):
        raise CardError(f"expected a simple name (letters, digits, '_' and '-', at most 64 characters; it names "
                        f"run directories), got {_short(name)}", "name", source)
    description = raw.get("description") or ""
    if not isinstance(description, str):
        raise CardError("expected a string", "description", source)
    state = _names(raw["state"], "state", source)
    n = len(state)

    action = raw["action"]
    if not isinstance(action, Mapping):
        raise CardError("expected a mapping with names, low, high", "action", source)
    extra = sorted(str(k) for k in set(action) - {"names", "low", "high"})
    if extra:
        raise CardError(f"unknown field(s) {', '.join(extra)} (expected names, low, high)", "action", source)
    for key in ("names", "low", "high"):
        if key not in action:
            raise CardError("is required", f"action.{key}", source)
    action_names = _names(action["names"], "action.names", source)
    m = len(action_names)
    low = _bounds_vector(action["low"], m, "action.low", source)
    high = _bounds_vector(action["high"], m, "action.high", source)
    if np.any(low > high):
        raise CardError(f"inverted bounds: low {low.tolist()} > high {high.tolist()}", "action", source)

    has_dynamics = raw.get("dynamics") is not None
    if has_dynamics and raw.get("dt") is None:
        raise CardError("is required (the time step of the dynamics)", "dt", source)
    dt = None if raw.get("dt") is None else _number(raw["dt"], "dt", source)
    if dt is not None and dt <= 0:
        raise CardError(f"must be positive, got {dt}", "dt", source)
    horizon = raw["horizon"]
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 1 <= horizon <= MAX_HORIZON:
        raise CardError(f"must be a positive integer of at most {MAX_HORIZON}, got {_short(horizon)}", "horizon", source)

    initial = _mapping(raw, "initial", source, required=True)
    missing = [s for s in state if s not in initial]
    extra = [k for k in initial if k not in state]
    if missing or extra:
        raise CardError(f"needs exactly one [low, high] per state variable; missing {missing}, unknown {extra}",
                        "initial", source)
    init_low = np.empty(n)
    init_high = np.empty(n)
    for i, s in enumerate(state):
        iv = initial[s]
        if isinstance(iv, (int, float)) and not isinstance(iv, bool):
            iv = [iv, iv]
        if not isinstance(iv, list) or len(iv) != 2:
            raise CardError(f"expected [low, high], got {_short(iv)}", f"initial.{s}", source)
        lo = _number(iv[0], f"initial.{s}", source)
        hi = _number(iv[1], f"initial.{s}", source)
        if lo > hi:
            raise CardError(f"empty (inverted) interval [{lo}, {hi}]", f"initial.{s}", source)
        init_low[i], init_high[i] = lo, hi

    constants = _mapping(raw, "constants", source)
    for k, v in constants.items():
        _names([k], f"constants.{k}", source)
        _number(v, f"constants.{k}", source)
    noise_raw = _mapping(raw, "noise", source)
    noise: dict[str, NoiseSpec] = {}
    for k, v in noise_raw.items():
        _names([k], f"noise.{k}", source)
        if not isinstance(v, Mapping) or set(v) != {"kind", "scale"}:
            raise CardError("expected {kind: normal|uniform, scale: number}", f"noise.{k}", source)
        if not isinstance(v["kind"], str) or v["kind"] not in ("normal", "uniform"):
            raise CardError(f"kind must be 'normal' or 'uniform', got {_short(v['kind'])}", f"noise.{k}", source)
        scale = _number(v["scale"], f"noise.{k}.scale", source)
        if scale < 0:
            raise CardError("scale must be non-negative", f"noise.{k}.scale", source)
        noise[k] = NoiseSpec(v["kind"], float(scale))
    define = _mapping(raw, "define", source)
    for k, v in define.items():
        _names([k], f"define.{k}", source)
        define[k] = _expression_text(v, f"define.{k}", source)
    flags = _mapping(raw, "flags", source)
    for k, v in flags.items():
        _names([k], f"flags.{k}", source)
        if not isinstance(v, str):
            raise CardError(f"expected a condition string, got {type(v).__name__}", f"flags.{k}", source)
        _expression_text(v, f"flags.{k}", source)
    all_names = [*state, *action_names, *constants, *noise, *define, *flags]
    if len(set(all_names)) != len(all_names):
        dup = sorted(x for x, count in Counter(all_names).items() if count > 1)
        raise CardError(f"names used twice across state/action/constants/noise/define/flags: {dup}", None, source)

    dynamics: tuple[str, ...] = ()
    if has_dynamics:  # a problem card (no dynamics) gets its transitions from an environment
        dynamics_raw = _mapping(raw, "dynamics", source, required=True)
        missing = [s for s in state if s not in dynamics_raw]
        extra = [k for k in dynamics_raw if k not in state]
        if missing or extra:
            raise CardError(f"needs one update expression per state variable; missing {missing}, unknown {extra}",
                            "dynamics", source)
        dynamics = tuple(_expression_text(dynamics_raw[s], f"dynamics.{s}", source) for s in state)
    elif noise:
        raise CardError("noise variables only enter dynamics; a problem card without dynamics cannot have them",
                        "noise", source)

    clip_low = clip_high = None
    if raw.get("state_clip") is not None:
        sc = _mapping(raw, "state_clip", source)
        if set(sc) != {"low", "high"}:
            raise CardError("expected {low: ..., high: ...}", "state_clip", source)
        clip_low = _bounds_vector(sc["low"], n, "state_clip.low", source)
        clip_high = _bounds_vector(sc["high"], n, "state_clip.high", source)
        if np.any(clip_low > clip_high):
            raise CardError("inverted bounds", "state_clip", source)
        if np.any(init_low < clip_low) or np.any(init_high > clip_high):
            raise CardError("the initial box must lie inside the state clip box", "state_clip", source)

    safe = raw["safe"]
    reward = raw["reward"]
    if not isinstance(safe, str):
        raise CardError("expected a formula string", "safe", source)
    reward = _expression_text(reward, "reward", source)
    if reward.strip() == ENV_REWARD and has_dynamics:
        raise CardError("'reward: env' (the environment's own reward) is for problem cards without dynamics; a "
                        "card with dynamics states its reward as an expression", "reward", source)
    allow_unsafe_initial = raw.get("allow_unsafe_initial", False)
    if not isinstance(allow_unsafe_initial, bool):
        raise CardError(f"expected true or false, got {_short(allow_unsafe_initial)}", "allow_unsafe_initial", source)

    card = Card(
        name=name.strip(), description=description.strip(), state_names=state, action_names=action_names,
        action_low=low, action_high=high, dt=dt, horizon=horizon, init_low=init_low, init_high=init_high,
        dynamics=dynamics, spec=safe, reward=reward, constants=constants, define=define,
        noise=noise, state_clip_low=clip_low, state_clip_high=clip_high,
        flags={k: v for k, v in flags.items()}, allow_unsafe_initial=allow_unsafe_initial, source=source,
    )
    # parse everything now, so that a bad card fails at load time with the field named
    if card.has_dynamics:
        card.dynamics_exprs()
    if not card.env_reward:
        card.reward_expr()
    card.flag_exprs()
    _check_initial_box(card)
    return card


def _exact_holds(spec, point: Sequence[Fraction]) -> bool:
    """The formula at a point of exact rationals, decided exactly (no rounding)."""
    from velm.spec.spec import _fold

    values = {symbol(n): sympy.Rational(v.numerator, v.denominator) for n, v in zip(spec.names, point)}
    truth = []
    for atom in spec.atoms:
        g = atom.expr.xreplace(values)
        truth.append(bool(g < 0) if atom.strict else bool(g <= 0))
    return bool(_fold(spec.tree, truth, lambda a, b: a and b, lambda a, b: a or b))


def _constant_false(spec) -> bool:
    """Whether the formula is false whatever its state-dependent atoms are (``1 <= 0``, ``x <= 1 and 2 < 1``)."""
    from velm.spec.spec import _fold

    def lift(atom) -> bool | None:  # None: depends on the state
        if atom.linear and all(c == 0 for c in atom.coeffs_exact):
            return bool(atom.const_exact < 0) if atom.strict else bool(atom.const_exact <= 0)
        return None

    def conj(a, b):
        return False if a is False or b is False else (True if a is True and b is True else None)

    def disj(a, b):
        return True if a is True or b is True else (False if a is False and b is False else None)

    return _fold(spec.tree, [lift(a) for a in spec.atoms], conj, disj) is False


def _check_initial_box(card: Card) -> None:
    """Refuse a formula that is false whatever the state, and (unless ``allow_unsafe_initial``) one that is
    false at the initial box's centre or at one of its corners (all corners up to 10 state variables, else
    the lowest and the highest). The points are the card's exact decimals and the formula is decided exactly.
    """
    spec = card.spec_obj()
    if _constant_false(spec):
        raise CardError(f"the safety formula {card.spec!r} is false in every state", "safe", card.source)
    if card.allow_unsafe_initial:
        return
    lo = [Fraction(repr(float(x))) for x in card.init_low]
    hi = [Fraction(repr(float(x))) for x in card.init_high]
    centre = [(a + b) / 2 for a, b in zip(lo, hi)]
    if not _exact_holds(spec, centre):
        raise CardError(
            f"the safety formula {card.spec!r} is false at the centre {[float(c) for c in centre]} of the initial "
            "box: the initial states must be safe (set allow_unsafe_initial: true if this is intended)",
            "initial", card.source)
    if card.n_state <= _MAX_CORNER_DIMENSION:
        corners = (tuple(hi[i] if (k >> i) & 1 else lo[i] for i in range(card.n_state))
                   for k in range(2**card.n_state))
    else:
        corners = iter([tuple(lo), tuple(hi)])
    for corner in corners:
        if not _exact_holds(spec, corner):
            raise CardError(
                f"the safety formula {card.spec!r} is false at the corner {[float(c) for c in corner]} of the "
                "initial box: the initial box must lie inside the safe set (set allow_unsafe_initial: true if "
                "this is intended)", "initial", card.source)


def load_card(path: str | Path) -> Card:
    """Read and validate a card from a ``.yaml``/``.yml``, ``.toml`` or ``.json`` file."""
    p = existing_file(path, CardError, "card file")
    if p.suffix not in (".yaml", ".yml", ".toml", ".json"):
        raise CardError(f"unknown card format {p.suffix!r}: use .yaml, .toml or .json", None, str(p))
    raw = parse_data(read_text_file(p, CardError, "card file"), p.suffix, CardError, str(p))
    return card_from_dict(raw, source=str(p))
