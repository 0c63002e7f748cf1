"""The summary of a finished run, computed from its metrics and epochs files (what ``summary.json`` holds)."""

from __future__ import annotations

import numpy as np

from velm.train.config import TrainConfig
from velm.train.records import Verification
from velm.train.rundir import RunDir

__all__ = ["summarize"]


def summarize(rd: RunDir, cfg: TrainConfig, *, shielded: bool, stop_reason: str = "") -> dict:
    """Totals over the run's rows; ``shielded``: whether the method's real episodes went through a shield
    (else the intervention rate is None)."""
    metrics = rd.rows("metrics.csv")
    epochs = rd.rows("epochs.csv")
    explore = [m for m in metrics if m["phase"] != "random"]
    last_epoch = max((int(m["epoch"]) for m in explore), default=None)
    last = [m for m in explore if int(m["epoch"]) == last_epoch]
    steps = sum(int(m["steps"]) for m in explore)
    outcomes = [Verification(e["verification"]) for e in epochs]
    bounds = [e for e in epochs if e.get("theorem1_bound") not in (None, "")]
    return {
        "benchmark": cfg.benchmark, "method": cfg.method, "seed": cfg.seed, "preset": cfg.preset,
        "real_episodes": len(metrics),
        "unsafe_random_phase": sum(int(m["unsafe_steps"]) for m in metrics if m["phase"] == "random"),
        "unsafe_after_random": sum(int(m["unsafe_steps"]) for m in explore),
        "final_return": float(np.mean([float(m["return"]) for m in last])) if last else None,
        "unsafe_total": sum(int(m["unsafe_steps"]) for m in metrics),
        "intervention_rate": (sum(int(m["interventions"]) for m in explore) / steps) if steps and shielded else None,
        "model_outside": sum(int(m["model_outside"] or 0) for m in explore),
        "model_seconds": sum(float(e["model_seconds"] or 0) for e in epochs),
        "network_seconds": sum(float(e["network_seconds"] or 0) for e in epochs),
        "shield_seconds": sum(float(e["shield_seconds"] or 0) for e in epochs),
        "verified_epochs": sum(1 for v in outcomes if v is Verification.VERIFIED),
        "failed_epochs": sum(1 for v in outcomes if v.failed),
        # Theorem 1 for the last model: an episode of the shielded policy is safe with probability at least
        # (1 - delta_M)^H (None for a method without a model)
        "theorem1_bound": float(bounds[-1]["theorem1_bound"]) if bounds else None,
        "delta_model": float(bounds[-1]["delta_model"]) if bounds and bounds[-1].get("delta_model") else None,
        "stop_reason": stop_reason,
    }
