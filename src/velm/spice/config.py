"""SPICE's settings (``spice.<key>`` of a run's configuration); the defaults are the reference code's."""

from __future__ import annotations

from dataclasses import dataclass

from velm.errors import ConfigError

__all__ = ["SpiceConfig"]


@dataclass(frozen=True)
class SpiceConfig:
    """The MARS model, its error bound, the shield and the Dyna ratio of SPICE."""

    horizon: int = 5                  #: steps of the weakest-precondition lookahead
    future_weight: float = 1e-4       #: QP weight of the later actions u_1..u_{H-1} (u_0's is 1)
    max_terms: int = 20               #: MARS: basis functions of the forward pass (intercept included)
    penalty: float = 1.0              #: MARS: GCV penalty per knot
    min_span: int = 20                #: MARS: data points between candidate knots (and at each end)
    threshold: float = 1e-3           #: MARS: the forward pass stops below this gain in R^2
    holdout_fraction: float = 0.2     #: transitions kept out of the fit; the error bound also covers them
    bound_slack: float = 0.01         #: error bound: + slack * sqrt(chi2_q(n)) in standardised units
    bound_quantile: float = 0.9       #: the q of that chi-square quantile
    polygon_sides: int = 16           #: sides of the inner polygon of a quadratic (disc) atom
    model_episodes_per_real: int = 7  #: Dyna: model episodes of SAC training per real episode (reference 70/10)

    def __post_init__(self) -> None:
        for k in ("horizon", "max_terms", "min_span", "model_episodes_per_real"):
            if not getattr(self, k) >= 1:
                raise ConfigError(f"spice.{k} must be at least 1, got {getattr(self, k)}")
        if self.max_terms < 2:
            raise ConfigError(f"spice.max_terms must be at least 2 (intercept and one term), got {self.max_terms}")
        for k in ("future_weight", "bound_slack", "penalty", "threshold"):
            if not getattr(self, k) >= 0.0:
                raise ConfigError(f"spice.{k} must be >= 0, got {getattr(self, k)}")
        if self.future_weight <= 0.0:
            raise ConfigError("spice.future_weight must be positive (the QP's Hessian must be positive definite)")
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ConfigError(f"spice.holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
        if not 0.0 < self.bound_quantile < 1.0:
            raise ConfigError(f"spice.bound_quantile must be in (0, 1), got {self.bound_quantile}")
        if self.polygon_sides < 3:
            raise ConfigError(f"spice.polygon_sides must be at least 3, got {self.polygon_sides}")
