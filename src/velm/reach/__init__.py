"""Sound Taylor-model reachability of discrete-time closed loops (see docs/soundness.md)."""

from velm.reach.engine import (
    BatchReachResult,
    CompiledModel,
    ReachResult,
    StepTM,
    compile_model,
    reach,
    reach_batch,
    split_box,
)

__all__ = [
    "BatchReachResult", "CompiledModel", "ReachResult", "StepTM", "compile_model", "reach", "reach_batch",
    "split_box",
]
