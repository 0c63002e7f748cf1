"""The ten built-in benchmarks and their Gymnasium registration."""

from __future__ import annotations

import difflib
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym

from velm.benchmarks.card import Card, load_card
from velm.datafile import is_file
from velm.errors import UnknownBenchmarkError

__all__ = ["names", "card", "make", "gym_id", "register_all", "resolve_card"]

#: built-in name -> Gymnasium id suffix
_GYM_NAMES = {
    "pendulum": "Pendulum",
    "acc": "ACC",
    "obstacle": "Obstacle",
    "obstacle_mid": "ObstacleMid",
    "road_2d": "Road2D",
    "car_racing": "CarRacing",
    "cartpole": "CartPole",
    "cartpole_move": "CartPoleMove",
    "cartpole_swing": "CartPoleSwing",
    "lalo": "LALO",
}


def names() -> list[str]:
    """The names of the built-in benchmarks, in the paper's order."""
    return list(_GYM_NAMES)


def gym_id(name: str) -> str:
    """The Gymnasium id of a built-in benchmark, e.g. ``velm/Pendulum-v0``."""
    if name not in _GYM_NAMES:
        raise UnknownBenchmarkError(f"unknown benchmark {name!r}; built-ins: {', '.join(names())}")
    return f"velm/{_GYM_NAMES[name]}-v0"


@lru_cache(maxsize=None)
def _builtin(name: str) -> Card:
    path = resources.files("velm.benchmarks").joinpath("cards", f"{name}.yaml")
    with resources.as_file(path) as p:
        c = load_card(p)
    return c


def card(name: str) -> Card:
    """The card of a built-in benchmark."""
    if name not in _GYM_NAMES:
        raise UnknownBenchmarkError(f"unknown benchmark {name!r}; built-ins: {', '.join(names())}")
    return _builtin(name)


def resolve_card(name_or_path: str | Path | Card) -> Card:
    """A built-in name, a card file path or a Card."""
    if isinstance(name_or_path, Card):
        return name_or_path
    s = str(name_or_path)
    if s in _GYM_NAMES:
        return card(s)
    if s.endswith((".yaml", ".yml", ".toml", ".json")) or is_file(s):
        return load_card(s)
    close = difflib.get_close_matches(s, names(), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise UnknownBenchmarkError(
        f"unknown benchmark {s[:100]!r}{hint}; built-ins: {', '.join(names())}; or give the path of a card file"
    )


def make(name: str | Path | Card, **overrides: Any) -> gym.Env:
    """A benchmark environment by built-in name or card path, with card fields overridden (``horizon=50``)."""
    from velm.benchmarks.env import VelmEnv

    c = resolve_card(name)
    if overrides:
        c = c.with_overrides(**overrides)
    return VelmEnv(c)


def _entry_point(name: str, **overrides: Any) -> gym.Env:
    from velm.benchmarks.env import VelmEnv

    c = card(name)
    return VelmEnv(c.with_overrides(**overrides) if overrides else c)


def register_all() -> None:
    """Register ``velm/<Name>-v0`` for every built-in (idempotent)."""
    for name in names():
        env_id = gym_id(name)
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="velm.benchmarks.registry:_entry_point",
                kwargs={"name": name},
                max_episode_steps=None,
                disable_env_checker=False,
            )
