"""Time-varying linear controllers and their distillation from a neural policy (Algorithm 3)."""

from velm.control.anchors import blend, fixed_point, lqr_anchors
from velm.control.distill import (
    DistillConfig,
    SynthesisFailure,
    VerifiedController,
    approximate,
    approximate_card,
    ridge_init,
)
from velm.control.inductive import box_losses, check_inductive, inductive_sweep
from velm.control.linear import TimeVaryingLinear
from velm.control.policy import as_batch_policy, rollout

__all__ = [
    "TimeVaryingLinear", "DistillConfig", "VerifiedController", "SynthesisFailure", "approximate",
    "approximate_card", "ridge_init", "box_losses", "check_inductive", "inductive_sweep", "as_batch_policy",
    "rollout", "lqr_anchors", "fixed_point", "blend",
]
