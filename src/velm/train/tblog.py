"""Optional TensorBoard (and other stable-baselines3 logger formats) output of a run.

One SB3 :class:`~stable_baselines3.common.logger.Logger` per run writes SB3's own training scalars (the agent
is attached to it) next to velm's safety scalars, so that one TensorBoard shows both:

- per real episode (x axis: real environment steps): ``real/return``, ``safety/unsafe_steps``,
  ``safety/cumulative_unsafe_steps``, ``safety/interventions``, ``safety/intervention_rate``,
  ``safety/outside_model``;
- per epoch: ``model/eps_max``, ``model/delta`` (delta_M), ``verify/verified`` (1 or 0), ``verify/theorem1_bound``,
  ``verify/imitation_loss`` and the seconds spent on model, network and shield (``time/...``).

Off by default: ``velm train ... --tensorboard DIR`` (or ``tensorboard=DIR`` in the config) turns it on.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from velm.errors import ConfigError

__all__ = ["RunLogger", "FORMATS", "EPISODE_SCALARS", "EPOCH_SCALARS"]

log = logging.getLogger(__name__)

#: the SB3 output formats a run may write (``stdout`` is left out: library code does not print)
FORMATS = ("tensorboard", "csv", "json", "log")

#: metrics.csv column -> scalar name, logged once per real episode
EPISODE_SCALARS = {
    "return": "real/return",
    "unsafe_steps": "safety/unsafe_steps",
    "cumulative_unsafe_steps": "safety/cumulative_unsafe_steps",
    "interventions": "safety/interventions",
    "intervention_rate": "safety/intervention_rate",
    "model_outside": "safety/outside_model",
}
#: epochs.csv column -> scalar name, logged once per epoch
EPOCH_SCALARS = {
    "eps_max": "model/eps_max",
    "delta_model": "model/delta",
    "theorem1_bound": "verify/theorem1_bound",
    "imitation_loss": "verify/imitation_loss",
    "model_seconds": "time/model_s",
    "network_seconds": "time/network_s",
    "shield_seconds": "time/shield_s",
}


def _number(value: Any) -> float | None:
    """A finite float from a metrics value (bools as 0/1), or None for empty and non-numeric cells."""
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, str):
        low = value.strip().lower()
        if low in ("true", "false"):
            return float(low == "true")
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, (int, float)) and math.isfinite(float(value)):
        return float(value)
    return None


class RunLogger:
    """SB3-format logging of one run into ``folder`` (created); ``formats`` from :data:`FORMATS`."""

    def __init__(self, folder: str | Path, formats: Sequence[str] = ("tensorboard",)):
        formats = list(formats)
        bad = [f for f in formats if f not in FORMATS]
        if bad or not formats:
            raise ConfigError(f"unknown log format(s) {bad or formats}; choose from {list(FORMATS)}")
        if "tensorboard" in formats:
            try:
                import tensorboard  # noqa: F401  (SB3's TensorBoard writer needs it)
            except ImportError as exc:
                raise ConfigError("TensorBoard logging needs the tensorboard package: "
                                  "pip install 'velm[tensorboard]'") from exc
        from stable_baselines3.common.logger import configure

        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the log directory {self.folder}: {exc}") from exc
        self.logger = configure(str(self.folder), formats)
        log.info("logging %s to %s", ", ".join(formats), self.folder)

    def attach(self, agent: Any) -> None:
        """Send the SB3 agent's own scalars (losses, entropy coefficient, ...) to the same output."""
        agent.set_logger(self.logger)

    def _write(self, values: Mapping[str, Any], names: Mapping[str, str], step: int) -> None:
        wrote = False
        for column, scalar in names.items():
            v = _number(values.get(column))
            if v is not None:
                self.logger.record(scalar, v)
                wrote = True
        if wrote:
            self.logger.dump(step=int(step))

    def episode(self, row: Mapping[str, Any], real_steps: int) -> None:
        """The safety scalars of one real episode (a metrics.csv row); x axis: real environment steps."""
        self._write(row, EPISODE_SCALARS, real_steps)

    def epoch(self, row: Mapping[str, Any], real_steps: int) -> None:
        """The per-epoch scalars (an epochs.csv row); ``verify/verified`` is 1 for a verified epoch, 0 for a
        failed one and absent for an epoch without verification (epoch 0, the sac method)."""
        outcome = str(row.get("verification", "n/a"))
        if outcome and not outcome.startswith("n/a"):  # n/a: the random phase, or a method without a shield
            self.logger.record("verify/verified", 1.0 if outcome == "verified" else 0.0)
        self._write(row, EPOCH_SCALARS, real_steps)

    def close(self) -> None:
        self.logger.close()
