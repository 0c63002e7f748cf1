"""A user's environment for a problem card: a Gymnasium env instance, a zero-argument factory, or a SPEC string
(``package.module:function``, ``path/to/file.py:function`` or a registered Gymnasium id such as ``Pendulum-v1``).

velm imports the module the user named and calls the function; it never evaluates text and never reads the
environment's code beyond calling ``reset`` and ``step``."""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from pathlib import Path
from typing import Any, Callable, Union

import gymnasium as gym

from velm.errors import ConfigError

__all__ = ["EnvSource", "resolve_env", "describe_env"]

#: what velm.train(env=...) accepts
EnvSource = Union[gym.Env, Callable[[], gym.Env], str]

_SPEC_HELP = ("expected package.module:function, path/to/file.py:function (a function of no arguments that "
              "returns a gymnasium.Env) or a registered Gymnasium id such as Pendulum-v1")
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _load_file(path: Path, spec: str):
    if not path.is_file():
        raise ConfigError(f"environment {spec!r}: no file {str(path)!r} (relative paths are read from the current "
                          f"directory {str(Path.cwd())!r})")
    name = f"velm_user_env_{abs(hash(str(path.resolve())))}"
    module_spec = importlib.util.spec_from_file_location(name, path)
    if module_spec is None or module_spec.loader is None:
        raise ConfigError(f"environment {spec!r}: {str(path)!r} cannot be imported as a Python module")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module      # what pickling and dataclasses inside the module expect
    try:
        module_spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[name]
        raise ConfigError(f"environment {spec!r}: importing {str(path)!r} raised {type(exc).__name__}: {exc}") from exc
    return module


def _load_module(name: str, spec: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"environment {spec!r}: no module {name!r} ({exc}); {_SPEC_HELP}") from exc
    except Exception as exc:
        raise ConfigError(f"environment {spec!r}: importing {name!r} raised {type(exc).__name__}: {exc}") from exc


def _factory(spec: str) -> Callable[[], Any]:
    where, _, func = spec.rpartition(":")
    if not where or not _IDENT.match(func):
        raise ConfigError(f"environment {spec!r}: {_SPEC_HELP}")
    is_file = where.endswith(".py") or "/" in where or "\\" in where
    module = _load_file(Path(where), spec) if is_file else _load_module(where, spec)
    fn = getattr(module, func, None)
    if fn is None:
        raise ConfigError(f"environment {spec!r}: {where!r} has no function {func!r}")
    if not callable(fn):
        raise ConfigError(f"environment {spec!r}: {func!r} in {where!r} is not a function")
    return fn


def _gym_id(spec: str) -> gym.Env:
    if spec not in gym.registry:
        raise ConfigError(f"environment {spec!r}: not a registered Gymnasium id and not a SPEC; {_SPEC_HELP}")
    return gym.make(spec)


def _call(fn: Callable[[], Any], what: str) -> gym.Env:
    try:
        env = fn()
    except Exception as exc:
        raise ConfigError(f"environment {what}: calling it raised {type(exc).__name__}: {exc}") from exc
    if not isinstance(env, gym.Env):
        raise ConfigError(f"environment {what}: it returned a {type(env).__name__}, not a gymnasium.Env")
    return env


def resolve_env(source: EnvSource) -> gym.Env:
    """The environment ``source`` names: an env is returned as it is, a factory is called, a SPEC is imported
    and called (or ``gymnasium.make``-d). Every failure is a :class:`ConfigError` saying what to fix."""
    if isinstance(source, gym.Env):
        return source
    if isinstance(source, str):
        spec = source.strip()
        if ":" not in spec:
            return _gym_id(spec)
        return _call(_factory(spec), repr(spec))
    if callable(source):
        return _call(source, getattr(source, "__qualname__", repr(source)))
    raise ConfigError(f"env must be a gymnasium.Env, a function returning one, or a SPEC string, got "
                      f"{type(source).__name__}")


def describe_env(source: EnvSource) -> str:
    """A short text naming ``source`` (for events and the model's meta)."""
    if isinstance(source, str):
        return source
    if isinstance(source, gym.Env):
        return f"{type(source.unwrapped).__name__} (object)"
    return f"{getattr(source, '__qualname__', type(source).__name__)} (factory)"
