"""Algorithm 1 end to end: run directories, metrics, checkpoints, resume, plots."""

from velm.train.config import SACConfig, TrainConfig, apply_overrides, preset
from velm.train.loop import RunResult, train

__all__ = ["RunResult", "SACConfig", "TrainConfig", "apply_overrides", "preset", "train"]
