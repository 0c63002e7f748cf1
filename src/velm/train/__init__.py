"""Algorithm 1 end to end: run directories, metrics, checkpoints, resume, plots.

``velm.train(benchmark, ...)`` is :func:`velm.train.loop.train`: the package itself is callable, so that both
``velm.train("pendulum")`` and ``velm.train.TrainConfig`` work.
"""

import sys as _sys
import types as _types

from velm.train.config import SACConfig, TrainConfig, apply_overrides, preset
from velm.train.loop import RunResult, train

__all__ = ["RunResult", "SACConfig", "TrainConfig", "apply_overrides", "preset", "train"]


class _CallableModule(_types.ModuleType):
    def __call__(self, *args, **kwargs):
        return train(*args, **kwargs)


_sys.modules[__name__].__class__ = _CallableModule
