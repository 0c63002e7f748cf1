"""Sound Taylor-model reachability of discrete-time closed loops (see docs/soundness.md).

``ReachOptions``, ``Status`` and ``PrecompiledModel`` load without the compiled kernels; the engine's names load
them on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

from velm.reach.compiled import PrecompiledModel
from velm.reach.options import ReachOptions, Status

__all__ = [
    "BatchReachResult", "CompiledModel", "PrecompiledModel", "ReachOptions", "ReachResult", "Status", "StepTM",
    "SymbolicSet", "compile_model", "reach", "reach_batch", "split_box",
]

_ENGINE = {"BatchReachResult", "CompiledModel", "ReachResult", "StepTM", "SymbolicSet", "compile_model", "reach",
           "reach_batch", "split_box"}


def __getattr__(name: str) -> Any:
    if name in _ENGINE:
        return getattr(importlib.import_module("velm.reach.engine"), name)
    raise AttributeError(f"module 'velm.reach' has no attribute {name!r}")
