"""Typed configuration trees: nested frozen dataclasses read from plain data and changed by dotted keys.

``override(cfg, {"distill.reach.order": "5"})`` walks the dataclass fields named by each key, converts the
value to the field's annotated type (strings from the command line are parsed; Python values are checked) and
rebuilds every changed level with ``dataclasses.replace``, so each level's own validation runs at once. An
unknown key names the valid keys of its level; a value of the wrong type names the key. :func:`build` makes a tree from
the plain data of a saved config (``config.json``) with the same checks.

Supported annotations: ``bool``, ``int``, ``float``, ``str``, ``tuple[X, ...]``, ``tuple[X, Y]``,
``Mapping[str, X]`` / ``dict[str, X]`` (keys are free: ``card.initial.theta``), ``X | None``, and nested
dataclasses.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping
from typing import Any

from velm.errors import ConfigError, VelmError

__all__ = ["override", "build", "to_data", "keys", "coerce"]

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_NONE = ("none", "null")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.init]


def keys(cls: type) -> list[str]:
    """The settable names of one level: plain fields as ``name``, sections as ``name.<key>``."""
    hints = _hints(cls)
    out = []
    for name in _fields(cls):
        t = hints[name]
        if _is_dataclass_type(t) or _mapping_value(t) is not None:
            out.append(f"{name}.<key>")
        else:
            out.append(name)
    return sorted(out)


def _is_dataclass_type(t: Any) -> bool:
    return isinstance(t, type) and dataclasses.is_dataclass(t)


def _optional(t: Any) -> tuple[Any, bool]:
    """(X, True) for ``X | None``; (t, False) otherwise."""
    if typing.get_origin(t) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(t)) == 2:
            return args[0], True
    return t, False


def _mapping_value(t: Any) -> Any:
    """X for ``Mapping[str, X]`` / ``dict[str, X]`` (optionally ``| None``), else None."""
    t, _ = _optional(t)
    if typing.get_origin(t) in (dict, Mapping, typing.Mapping):
        return typing.get_args(t)[1]
    return None


_NAMES = {bool: ("true/false", "true/false values"), int: ("an integer", "integers"), float: ("a number", "numbers"),
          str: ("a string", "strings")}


def _describe(t: Any) -> str:
    t, opt = _optional(t)
    if typing.get_origin(t) is tuple:
        args = typing.get_args(t)
        plural = _NAMES.get(args[0], (None, str(args[0])))[1]
        text = f"comma-separated {plural}" if len(args) == 2 and args[1] is Ellipsis else \
            f"{len(args)} comma-separated {plural}"
    else:
        text = _NAMES.get(t, (getattr(t, "__name__", str(t)),))[0]
    return text + (" or none" if opt else "")


def coerce(value: Any, t: Any, key: str) -> Any:
    """``value`` as type ``t``: strings are parsed, other values checked (ints are accepted for floats, lists
    for tuples). Raises ConfigError naming ``key``."""
    inner, optional = _optional(t)
    if optional:
        if value is None or (isinstance(value, str) and value.strip().lower() in _NONE):
            return None
        t = inner
    bad = ConfigError(f"{key}: expected {_describe(t)}, got {value!r}")
    if t is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise bad
    if t is int:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                raise bad from None
        raise bad
    if t is float:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, (int, float)):
            v = float(value)
        elif isinstance(value, str):
            try:
                v = float(value.strip())
            except ValueError:
                raise bad from None
        else:
            raise bad
        if math.isnan(v):
            raise bad
        return v
    if t is str:
        if isinstance(value, str):
            return value
        raise bad
    if typing.get_origin(t) is tuple:
        args = typing.get_args(t)
        if isinstance(value, str):
            items = [x for x in value.strip().strip("()[]").split(",") if x.strip()]
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise bad
        if len(args) == 2 and args[1] is Ellipsis:
            types_ = [args[0]] * len(items)
        elif len(items) == len(args):
            types_ = list(args)
        else:
            raise bad
        return tuple(coerce(x, u, key) for x, u in zip(items, types_))
    value_t = _mapping_value(t)
    if value_t is not None:
        if not isinstance(value, Mapping):
            raise bad
        return {str(k): coerce(v, value_t, f"{key}.{k}") for k, v in value.items()}
    if _is_dataclass_type(t):
        if isinstance(value, t):
            return value
        if isinstance(value, Mapping):
            return build(t, value, key)
        raise ConfigError(f"{key} is a section: set {key}.<key> (keys: {', '.join(keys(t))})")
    raise ConfigError(f"{key}: cannot set a field of type {t}")  # an annotation this module does not know


def _construct(cls: type, values: Mapping[str, Any], where: str, base: Any = None) -> Any:
    """``cls(**values)`` (or ``replace(base, **values)``) with its validation errors naming ``where``."""
    try:
        return dataclasses.replace(base, **values) if base is not None else cls(**values)
    except VelmError as exc:
        raise ConfigError(f"{where}: {exc}" if where else str(exc)) from exc


def _unknown(cls: type, name: str, where: str) -> ConfigError:
    full = f"{where}.{name}" if where else name
    scope = f"{where} keys" if where else "keys"
    return ConfigError(f"unknown key {full!r}; {scope}: {', '.join(keys(cls))}")


def build(cls: type, data: Mapping[str, Any], where: str = "") -> Any:
    """A ``cls`` tree from plain data (nested mappings); unknown keys and wrong types are ConfigErrors."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {data!r}")
    hints = _hints(cls)
    names = set(_fields(cls))
    values = {}
    for name, value in data.items():
        if name not in names:
            raise _unknown(cls, name, where)
        values[name] = coerce(value, hints[name], f"{where}.{name}" if where else name)
    return _construct(cls, values, where)


def override(obj: Any, changes: Mapping[str, Any], where: str = "") -> Any:
    """A copy of the dataclass tree ``obj`` with the fields at the dotted keys of ``changes`` set.

    Every key and value is checked before anything is built; each level is then rebuilt once with all of its
    changes (so that checks relating two fields, such as ``top_b <= directions``, see the final values).
    """
    cls = type(obj)
    hints = _hints(cls)
    direct: dict[str, Any] = {}
    sections: dict[str, dict[str, Any]] = {}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        full = f"{where}.{head}" if where else head
        if head not in _fields(cls):
            raise _unknown(cls, head, where)
        t = hints[head]
        inner, _ = _optional(t)
        if not rest:
            direct[head] = coerce(value, t, full)
        elif _is_dataclass_type(inner):
            sections.setdefault(head, {})[rest] = value
        elif _mapping_value(t) is not None:
            merged = direct.setdefault(head, dict(getattr(obj, head) or {}))
            merged[rest] = coerce(value, _mapping_value(t), f"{full}.{rest}")
        else:
            raise ConfigError(f"{full} is not a section; set {full}=<value> ({_describe(t)})")
    for head, sub in sections.items():
        base = direct.get(head, getattr(obj, head))
        if base is None:
            base = _optional(hints[head])[0]()
        direct[head] = override(base, sub, f"{where}.{head}" if where else head)
    return _construct(cls, direct, where, base=obj) if direct else obj


def to_data(obj: Any) -> Any:
    """Plain data (dicts, lists, numbers, strings) of a dataclass tree, readable back by :func:`build`."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_data(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, Mapping):
        return {str(k): to_data(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_data(v) for v in obj]
    return obj
