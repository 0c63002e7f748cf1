"""Training methods over shared parts: run directories, real-episode recording, checkpoints, the SAC agent,
metrics rows, summary and plots; one module per method in :mod:`velm.train.methods`.

``velm.train(benchmark, ...)`` is :func:`velm.train.driver.train`: the package itself is callable, so that both
``velm.train("pendulum")`` and ``velm.train.TrainConfig`` work.
"""

import sys as _sys
import types as _types

from velm.train.config import SACConfig, TrainConfig, apply_overrides, preset
from velm.train.driver import RunResult, train

__all__ = ["RunResult", "SACConfig", "TrainConfig", "apply_overrides", "preset", "train"]


class _CallableModule(_types.ModuleType):
    def __call__(self, *args, **kwargs):
        return train(*args, **kwargs)


_sys.modules[__name__].__class__ = _CallableModule
