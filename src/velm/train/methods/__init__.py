"""The training methods, one module each, found by name.

A method is a :class:`~velm.train.methods.base.Method` subclass in its own module; adding one (``--method
spice``) is a new module and one line in ``_REGISTRY``. Nothing is imported until a method is asked for.
"""

from __future__ import annotations

import importlib

from velm.errors import ConfigError

__all__ = ["names", "describe", "get"]

#: method name -> (module:class, one-line description)
_REGISTRY: dict[str, tuple[str, str]] = {
    "velm": ("velm.train.methods.velm:Velm", "shielded, Algorithm 1"),
    "sac": ("velm.train.methods.sac:UnshieldedSAC", "unshielded baseline, real env"),
    "spice": ("velm.train.methods.spice:Spice", "SPICE baseline: MARS model, weakest-precondition QP shield"),
    "mbppo_lag": ("velm.train.methods.mbppo_lag:MBPPOLagrangian", "PPO-Lagrangian on a model ensemble, unshielded"),
}


def names() -> tuple[str, ...]:
    """The method names ``velm train --method`` accepts."""
    return tuple(_REGISTRY)


def describe() -> str:
    """``name (description) | ...`` for help texts."""
    return " | ".join(f"{k} ({d})" for k, (_, d) in _REGISTRY.items())


def get(name: str) -> type:
    """The method class registered as ``name``."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown method {name!r}; methods: {', '.join(_REGISTRY)}")
    path, _ = _REGISTRY[name]
    module, cls = path.split(":")
    return getattr(importlib.import_module(module), cls)
