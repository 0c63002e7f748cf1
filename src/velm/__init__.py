"""velm: verified safe exploration in reinforcement learning over learned symbolic models.

Importing ``velm`` loads nothing else: ``velm.make`` (the benchmark environments, Gymnasium), ``velm.train``
(Algorithm 1, torch and stable-baselines3), ``velm.load`` (a trained run's shielded policy, :mod:`velm.deploy`)
and every subpackage (``velm.reach``, ``velm.spec``, ...) are imported on first use, so that
``import velm.interval`` stays light.

The Gymnasium ids ``velm/<Name>-v0`` are registered when :mod:`velm.benchmarks` is imported (``velm.make``
does it, and so does ``import velm`` when Gymnasium is already loaded); without any import,
``gymnasium.make("velm.benchmarks:velm/Pendulum-v0")`` imports it first.
"""

import importlib as _importlib
import sys as _sys

__version__ = "0.1.0"

#: the subpackages and modules that ``velm.<name>`` imports on first access
_SUBMODULES = frozenset({
    "bench", "benchmarks", "certificate", "cli", "control", "deploy", "errors", "experiments", "expr", "interval",
    "mbppo", "model", "reach", "rounding", "shield", "spec", "spice", "train",
})

__all__ = ["load", "make", "train", "__version__"]


def __getattr__(name: str):
    if name == "make":
        from velm.benchmarks import make

        return make
    if name == "load":
        from velm.deploy import load

        return load
    if name in _SUBMODULES:  # velm.train is the callable package: velm.train("pendulum") runs Algorithm 1
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), "load", "make", *_SUBMODULES})


if "gymnasium" in _sys.modules:  # Gymnasium is loaded already: register velm/<Name>-v0 as an eager import did
    _importlib.import_module(f"{__name__}.benchmarks")
