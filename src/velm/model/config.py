"""Typed settings of model learning (both backends, the data split and the error bound)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any, Mapping

from velm import configtree
from velm.errors import ConfigError

__all__ = ["SparseConfig", "OperonConfig", "LearnConfig"]

_TRIG_MODES = ("none", "single", "products")


@dataclass(frozen=True)
class SparseConfig:
    """Sequentially thresholded least squares over a library built from the paper's grammar.

    The library is tried in rungs of growing size (polynomials; plus sin/cos of the state variables; plus
    their products with state/action monomials; plus a rational denominator ``1 + d·psi``); each rung gives
    candidates along a path of thresholds and along a forward-selection path. The sparsest candidate whose
    validation error is within ``tolerance`` plus one standard error of the best is kept and refitted on
    all fitting data (see docs/models.md).
    """

    degree: int = 2  #: total degree of the state/action monomials
    trig: str = "products"  #: "none", "single" (sin/cos added) or "products" (times monomials)
    trig_degree: int = 2  #: per-variable trig monomials: 1 -> sin, cos; 2 -> adds sin*cos, cos**2
    rational: bool = True  #: also try f = num / (1 + d . psi) with psi the per-variable trig monomials
    thresholds: tuple[float, ...] = (0.0, 1e-10, 1e-8, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.03, 0.1, 0.3)
    ridge: float = 1e-12  #: Tikhonov weight on the column-normalised coefficients
    max_iter: int = 10  #: STLSQ iterations per threshold
    val_fraction: float = 0.25  #: part of the fitting data used to choose rung and threshold
    tolerance: float = 0.05  #: relative validation slack within which the sparsest candidate wins
    max_columns_ratio: float = 0.7  #: a rung with more columns than this times the rows is screened first
    min_denominator: float = 0.05  #: a rational fit whose |denominator| gets below this on the data is refused
    max_forward: int = 30  #: length of the forward-selection path added to the STLSQ candidates
    screen_trig_vars: bool = True  #: also try the products/rational rungs with one trig variable at a time

    def __post_init__(self) -> None:
        if self.degree < 1:
            raise ConfigError(f"sparse.degree must be at least 1, got {self.degree}")
        if self.trig not in _TRIG_MODES:
            raise ConfigError(f"sparse.trig must be one of {_TRIG_MODES}, got {self.trig!r}")
        if self.trig_degree not in (1, 2):
            raise ConfigError(f"sparse.trig_degree must be 1 or 2, got {self.trig_degree}")
        if not self.thresholds or any(t < 0 for t in self.thresholds):
            raise ConfigError("sparse.thresholds must be a non-empty list of non-negative numbers")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"sparse.val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.ridge < 0 or self.tolerance < 0 or self.max_iter < 1:
            raise ConfigError("sparse.ridge and sparse.tolerance must be >= 0 and sparse.max_iter >= 1")
        if not 0.0 < self.max_columns_ratio <= 1.0:
            raise ConfigError(f"sparse.max_columns_ratio must be in (0, 1], got {self.max_columns_ratio}")


@dataclass(frozen=True)
class OperonConfig:
    """pyoperon ``SymbolicRegressor`` settings (one regressor per state dimension, fitting s' - s)."""

    population_size: int = 1000
    generations: int = 200
    max_length: int = 40
    max_depth: int = 10
    n_threads: int = 2  #: the cores of this machine
    local_iterations: int = 5  #: Levenberg-Marquardt steps on the constants of each individual
    #: fitness evaluations (residual + Jacobian) x (fitting rows + 1000) per model, split evenly over the
    #: state dimensions; with ``generations`` it is what ends a fit (see velm.model.operon.evaluations_per_dim)
    evaluation_budget: float = 2.4e9
    time_limit: float = 600.0  #: safety net, seconds for the whole model (split over the dimensions); hitting it is reported
    objective: str = "mse"
    symbols: str = "add,sub,mul,div,sin,cos,constant,variable"  #: the paper's grammar (Fig. 1)
    max_refits: int = 3  #: refits with a new seed when an expression yields NaN/inf on the data
    sig_digits: int = 8  #: significant digits kept by the simplifier (operon computes in float32)

    def __post_init__(self) -> None:
        if self.population_size < 2 or self.generations < 1 or self.max_length < 3:
            raise ConfigError("operon: population_size >= 2, generations >= 1 and max_length >= 3 are required")
        if self.n_threads < 1 or self.local_iterations < 0 or self.time_limit <= 0 or not self.evaluation_budget > 0:
            raise ConfigError(
                "operon: n_threads >= 1, local_iterations >= 0, evaluation_budget > 0 and time_limit > 0 are required"
            )
        allowed = {"add", "sub", "mul", "div", "sin", "cos", "constant", "variable"}
        extra = set(self.symbols.split(",")) - allowed
        if extra:
            raise ConfigError(
                f"operon.symbols may only use the paper's grammar {sorted(allowed)}; got {sorted(extra)} "
                "(the verifier and the expression parser support no other primitive)"
            )

    @classmethod
    def test_preset(cls) -> "OperonConfig":
        """Small and quick (a few seconds per model): for tests."""
        return cls(population_size=200, generations=30, max_length=30, local_iterations=5, time_limit=60.0)

    @classmethod
    def medium_preset(cls) -> "OperonConfig":
        """Between the test and the default preset (about 16 s per model here); enough for cartpole."""
        return cls(population_size=500, generations=100, max_length=40, local_iterations=5, time_limit=600.0)


@dataclass(frozen=True)
class LearnConfig:
    """Everything :func:`velm.model.learn` can be told. See docs/models.md for the meaning of the bound."""

    sparse: SparseConfig = field(default_factory=SparseConfig)
    operon: OperonConfig = field(default_factory=OperonConfig)
    fit_fraction: float = 0.5  #: share of the clean transitions used for fitting; the rest bounds the error
    beta: float = 0.05  #: the bound holds with confidence 1 - beta (jointly over all state dimensions)
    inflation: float = 1.1  #: eps = inflation * max held-out residual (per dimension)
    eps_floor: float = 1e-9  #: eps >= eps_floor * max(1, max |s'|), covers float rounding of the real env
    min_samples: int = 20  #: at least this many clean transitions in each of the two parts
    max_bad_fraction: float = 0.1  #: refuse data with more non-finite rows than this share
    fallback: bool = True  #: when operon keeps producing non-finite expressions, fit that dimension with sparse

    def __post_init__(self) -> None:
        if not 0.0 < self.fit_fraction < 1.0:
            raise ConfigError(f"fit_fraction must be in (0, 1), got {self.fit_fraction}")
        if not 0.0 < self.beta < 1.0:
            raise ConfigError(f"beta must be in (0, 1), got {self.beta}")
        if self.inflation < 1.0:
            raise ConfigError(f"inflation must be >= 1 (eps must cover every held-out residual), got {self.inflation}")
        if self.eps_floor < 0 or self.min_samples < 2 or not 0.0 <= self.max_bad_fraction < 1.0:
            raise ConfigError("eps_floor >= 0, min_samples >= 2 and max_bad_fraction in [0, 1) are required")

    # ------------------------------------------------------------------ presets and (de)serialisation
    @classmethod
    def test_preset(cls) -> "LearnConfig":
        return cls(operon=OperonConfig.test_preset())

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LearnConfig":
        """The settings from plain data (``to_dict``'s form); unknown keys and wrong types are ConfigErrors."""
        return configtree.build(cls, d)

    def with_(self, **changes: Any) -> "LearnConfig":
        return replace(self, **changes)
