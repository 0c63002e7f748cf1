"""Settings of the shield a training run explores with."""

from __future__ import annotations

from dataclasses import dataclass

from velm.errors import ConfigError

__all__ = ["ShieldConfig"]


@dataclass(frozen=True)
class ShieldConfig:
    """How many verified tubes the shield of a run holds (``shield.max_tubes``)."""

    #: tubes in the shield: this epoch's verified controller and the newest earlier ones that are still
    #: inductive for the current model (1: the paper's single controller)
    max_tubes: int = 4

    def __post_init__(self) -> None:
        if not isinstance(self.max_tubes, int) or self.max_tubes < 1:
            raise ConfigError(f"shield.max_tubes must be an integer >= 1, got {self.max_tubes!r}")
