"""Symbolic environment models F(s, a) = f(s, a) + [-eps, eps]: learning, error bound, validity, model env."""

from velm.model.bound import ErrorBound, scenario_bound
from velm.model.config import LearnConfig, OperonConfig, SparseConfig
from velm.model.learn import BACKENDS, learn
from velm.model.metrics import nrmse, open_loop_error
from velm.model.symbolic import SymbolicModel
from velm.model.validity import ValidityReport, needs_relearn, validity

__all__ = [
    "SymbolicModel", "learn", "BACKENDS", "LearnConfig", "SparseConfig", "OperonConfig", "ErrorBound",
    "scenario_bound", "validity", "ValidityReport", "needs_relearn", "nrmse", "open_loop_error",
    "LearnedModelEnv", "VectorModelEnv",
]


def __getattr__(name: str):
    # the environments import stable-baselines3 (and torch): load them only when asked for
    if name in ("LearnedModelEnv", "VectorModelEnv", "ModelStepper"):
        from velm.model import env

        return getattr(env, name)
    raise AttributeError(f"module 'velm.model' has no attribute {name!r}")
