"""The options of a reachability call, validated once, and the statuses a call can end with.

Every default of the engine is written here and nowhere else: distillation, the shield, the benchmarks and
the CLI read them from :class:`ReachOptions`.
"""

from __future__ import annotations

import enum
import math
import numbers
from dataclasses import dataclass, fields, replace
from typing import Any

from velm.errors import ReachError

__all__ = ["ReachOptions", "Status", "MAX_ORDER", "MAX_QUEUE", "MAX_HORIZON"]

#: Orders above this make the monomial tables of 6+ states too large to be useful (C(n+k, k) terms).
MAX_ORDER = 12
#: The symbolic-remainder queue holds at most this many blocks (each n columns).
MAX_QUEUE = 10_000
#: Longest horizon a single call accepts (the sets are stored for every step).
MAX_HORIZON = 100_000


class Status(str, enum.Enum):
    """How a reachability computation ended. Only ``OK`` means every bound behind the sets was computed."""

    OK = "ok"
    DIVERGED = "diverged"
    DENOMINATOR = "denominator may vanish"

    def __str__(self) -> str:  # so that f-strings and CSV files show the plain value
        return self.value


def _finite_positive(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ReachError(f"reach option {name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ReachError(f"reach option {name} must be finite and > 0, got {value!r}")
    return v


def _int_in(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ReachError(f"reach option {name} must be an integer, got {value!r}")
    v = int(value)
    if not lo <= v <= hi:
        raise ReachError(f"reach option {name} must be in [{lo}, {hi}], got {value!r}")
    return v


@dataclass(frozen=True)
class ReachOptions:
    """Tuning of the Taylor-model engine; every value allowed here is sound (docs/soundness.md §6).

    ``order``: Taylor-model order k (>= 1: order 0 cannot carry the linear part of the set);
    ``cutoff``: coefficients below it are swept into the remainder; ``remainder_queue``: blocks of the
    symbolic remainder kept before the oldest is boxed; ``divergence``: a set wider than this counts as
    diverged; ``jac_pad``: relative padding of the box the interval Jacobian is evaluated on;
    ``jac_lookahead``: stretch of that box by this many times the last step's move (None: 4 for Jacobians
    with sin/cos/exp/division, else 0); ``rescale``: the cutoff in Flow*'s normalised units.
    """

    order: int = 4
    cutoff: float = 1e-10
    remainder_queue: int = 100
    divergence: float = 1e8
    jac_pad: float = 0.02
    jac_lookahead: float | None = None
    rescale: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "order", _int_in("order", self.order, 1, MAX_ORDER))
        set_(self, "remainder_queue", _int_in("remainder_queue", self.remainder_queue, 1, MAX_QUEUE))
        set_(self, "cutoff", _finite_positive("cutoff", self.cutoff))
        set_(self, "divergence", _finite_positive("divergence", self.divergence))
        try:
            pad = float(self.jac_pad)
        except (TypeError, ValueError):
            raise ReachError(f"reach option jac_pad must be a number, got {self.jac_pad!r}") from None
        if not (math.isfinite(pad) and 0.0 <= pad <= 10.0):
            raise ReachError(f"reach option jac_pad must be in [0, 10], got {self.jac_pad!r}")
        set_(self, "jac_pad", pad)
        if self.jac_lookahead is not None:
            try:
                look = float(self.jac_lookahead)
            except (TypeError, ValueError):
                raise ReachError(f"reach option jac_lookahead must be a number or None, "
                                 f"got {self.jac_lookahead!r}") from None
            if not (math.isfinite(look) and 0.0 <= look <= 1000.0):
                raise ReachError(f"reach option jac_lookahead must be in [0, 1000] or None, "
                                 f"got {self.jac_lookahead!r}")
            set_(self, "jac_lookahead", look)
        if not isinstance(self.rescale, bool):
            raise ReachError(f"reach option rescale must be True or False, got {self.rescale!r}")

    @classmethod
    def names(cls) -> list[str]:
        """The option names, in declaration order."""
        return [f.name for f in fields(cls)]

    @classmethod
    def from_kwargs(cls, base: "ReachOptions | None" = None, **kwargs: Any) -> "ReachOptions":
        """``base`` (default: the defaults) with ``kwargs`` replaced; unknown names are an error."""
        bad = sorted(set(kwargs) - set(cls.names()))
        if bad:
            raise ReachError(f"unknown reach option(s) {bad}; valid: {cls.names()}")
        return replace(base or cls(), **kwargs)
