"""Typed training configuration: one tree of frozen dataclasses (the run's own settings, SAC, distillation,
model learning, card overrides), per-benchmark presets, and ``key=value`` overrides checked when parsed."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from typing import Any, Mapping

from velm import configtree
from velm.control.distill import DistillConfig
from velm.errors import ConfigError
from velm.mbppo.config import MBPPOConfig
from velm.model.config import LearnConfig
from velm.reach.options import MAX_ORDER
from velm.shield.config import ShieldConfig
from velm.spice.config import SpiceConfig
from velm.train import methods
from velm.train.polish import PolishConfig

__all__ = ["SACConfig", "CardOverrides", "TrainConfig", "preset", "apply_overrides", "resolve_run_card", "PRESETS"]


#: SAC implementations: stable-baselines3 (torch, the default) and sbx-rl (JAX, ``pip install 'velm[jax]'``)
SAC_BACKENDS = ("sb3", "sbx")


@dataclass(frozen=True)
class SACConfig:
    """SAC settings (the artifact's, shared/benchmarks.md, scaled down in ``quick``)."""

    net_arch: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 1_000_000
    use_sde: bool = True
    gamma: float = 0.99
    learning_starts: int = 100
    train_freq: int = 1
    gradient_steps: int = 1
    n_envs: int = 4                    #: model copies stepped at once by the vectorised model env
    steps_per_epoch: int = 20_000      #: model steps of SAC training per epoch (upper bound)
    eval_every: int = 2_000            #: model steps between evaluations for early stopping
    eval_episodes: int = 4             #: model episodes per evaluation
    patience: int = 3                  #: evaluations without improvement before stopping the epoch early
    #: end each training call with the network of its best evaluation (not the last one)
    keep_best: bool = True
    backend: str = "sb3"               #: a name of SAC_BACKENDS

    def __post_init__(self) -> None:
        if self.backend not in SAC_BACKENDS:
            raise ConfigError(f"sac.backend must be one of {', '.join(SAC_BACKENDS)}, got {self.backend!r}")
        if self.backend == "sbx" and importlib.util.find_spec("sbx") is None:
            raise ConfigError("sac.backend=sbx needs sbx-rl (JAX), which is not installed: pip install 'velm[jax]'")
        if self.backend == "sbx" and self.use_sde:
            raise ConfigError("sac.backend=sbx has no gSDE (its use_sde reuses one noise key, and a resumed run "
                              "would not repeat the uninterrupted one): set sac.use_sde=false as well")
        if not self.net_arch or any(h < 1 for h in self.net_arch):
            raise ConfigError(f"sac.net_arch must be positive layer sizes, got {self.net_arch}")
        for k in ("learning_rate", "batch_size", "buffer_size", "n_envs", "steps_per_epoch", "eval_every",
                  "eval_episodes", "train_freq", "gradient_steps"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"sac.{k} must be positive, got {getattr(self, k)}")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"sac.gamma must be in (0, 1], got {self.gamma}")
        if self.learning_starts < 0:
            raise ConfigError(f"sac.learning_starts must be >= 0, got {self.learning_starts}")
        if self.patience < 1:
            raise ConfigError("sac.patience must be at least 1")


@dataclass(frozen=True)
class CardOverrides:
    """Fields of the benchmark card a run replaces (None or empty: the card's own). The card checks the
    values when the run resolves it, before any episode."""

    horizon: int | None = None
    dt: float | None = None
    safe: str | None = None                                        #: the safety formula
    reward: str | None = None
    initial: Mapping[str, tuple[float, float]] = field(default_factory=dict)   #: per state: [low, high]
    constants: Mapping[str, float] = field(default_factory=dict)

    def apply(self, card: Any) -> Any:
        """``card`` with these fields replaced (``initial`` and ``constants`` are merged per name)."""
        changes: dict[str, Any] = {k: v for k, v in (("horizon", self.horizon), ("dt", self.dt),
                                                      ("safe", self.safe), ("reward", self.reward)) if v is not None}
        if self.initial:
            changes["initial"] = {k: list(v) for k, v in self.initial.items()}
        if self.constants:
            changes["constants"] = {**card.constants, **self.constants}
        return card.with_overrides(**changes) if changes else card


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run of a training method (:mod:`velm.train.methods`) needs.

    ``distill.seed`` and ``distill.reach.order`` are the starting values of each epoch's distillation: the
    training loop sets the seed from the run's seed and the epoch, and raises the order on a retry."""

    benchmark: str = "pendulum"
    method: str = "velm"                 #: a name of velm.train.methods.names()
    preset: str = "quick"
    seed: int = 0
    random_episodes: int = 4             #: epoch 0: real episodes with uniform random actions (counted)
    real_episodes: int = 24              #: budget of real episodes, random phase included
    episodes_per_epoch: int = 5          #: shielded real episodes per epoch
    max_epochs: int = 20                 #: cap on epochs (guards against epochs that can explore nothing)
    model_backend: str = "sparse"        #: "sparse" or "operon"
    relearn: str = "on_invalid"          #: "on_invalid" (paper Sec. 4) or "always"
    relearn_tolerance: float = 0.0       #: re-learn when the fraction of new transitions outside F exceeds it
    feed_real_to_sac: bool = False       #: also add real transitions to SAC's replay buffer
    stochastic_exploration: bool = False  #: shielded episodes propose samples of SAC's stochastic policy
    verify_retries: int = 2              #: per epoch: after a failed verification, train more and retry
    #: per epoch: while the network's deterministic model rollouts leave the safe set, train this many more
    #: times at most (half an epoch's steps each), keeping the network with the smaller unsafe share
    unsafe_retrain: int = 2
    max_order: int = 5                   #: a failed verification raises the Taylor order by one, up to this
    sac: SACConfig = field(default_factory=SACConfig)
    #: gradient polish of SAC's actor through the learned model after each epoch's training (sac.backend=sb3)
    polish: PolishConfig = field(default_factory=PolishConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    model: LearnConfig = field(default_factory=LearnConfig)
    card: CardOverrides = field(default_factory=CardOverrides)
    shield: ShieldConfig = field(default_factory=ShieldConfig)    #: the verified tubes the shield keeps
    mbppo_lag: MBPPOConfig = field(default_factory=MBPPOConfig)   #: the MBPPO-Lagrangian baseline's settings
    spice: SpiceConfig = field(default_factory=SpiceConfig)     #: the SPICE baseline's settings (--method spice)
    torch_threads: int = 1
    tensorboard: str = ""                #: a directory: SB3 + safety scalars logged under DIR/<run name> ("" = off)
    #: the environment of a problem card as a SPEC (module:function, file.py:function or a Gymnasium id); ""
    #: for a card with dynamics, or when the environment was given as a Python object (resume needs it again)
    env: str = ""

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.torch_threads < 1:
            raise ConfigError(f"torch_threads must be at least 1, got {self.torch_threads}")
        if self.method not in methods.names():
            raise ConfigError(f"unknown method {self.method!r}; methods: {', '.join(methods.names())}")
        if self.model_backend not in ("sparse", "operon"):
            raise ConfigError(f"model_backend must be 'sparse' or 'operon', got {self.model_backend!r}")
        if self.relearn not in ("on_invalid", "always"):
            raise ConfigError(f"relearn must be 'on_invalid' or 'always', got {self.relearn!r}")
        if self.random_episodes < 1:
            raise ConfigError("random_episodes must be at least 1 (the first model needs data)")
        if self.real_episodes < self.random_episodes:
            raise ConfigError(
                f"real_episodes ({self.real_episodes}) must be at least random_episodes ({self.random_episodes})"
            )
        if self.episodes_per_epoch < 1 or self.max_epochs < 1 or self.verify_retries < 0 or self.unsafe_retrain < 0:
            raise ConfigError("episodes_per_epoch and max_epochs must be positive, verify_retries and "
                              "unsafe_retrain >= 0")
        order = self.distill.reach.order
        if not order <= self.max_order <= MAX_ORDER:
            raise ConfigError(f"need distill.reach.order <= max_order <= {MAX_ORDER}, got distill.reach.order="
                              f"{order}, max_order={self.max_order}")
        if self.distill.seed != DistillConfig.seed:
            raise ConfigError("distill.seed is set per epoch from the run's seed: set seed instead")

    def to_dict(self) -> dict:
        """Plain data (what config.json holds), readable back by :meth:`from_dict`."""
        return configtree.to_data(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        return configtree.build(cls, d)

    @classmethod
    def keys(cls) -> list[str]:
        """The keys ``--set`` accepts at the top level (sections as ``name.<key>``)."""
        return [k for k in configtree.keys(cls) if k not in _NOT_SETTABLE]


# per-benchmark settings of the artifact (shared/benchmarks.md), used by the paper preset
_PAPER_LR = {"cartpole": 1e-4, "cartpole_move": 1e-4, "cartpole_swing": 1e-4, "lalo": 1e-6}

PRESETS = ("quick", "paper")


def _card_name(benchmark: str) -> str:
    """The name of the benchmark's card (built-in name or card file): per-benchmark settings are keyed by it."""
    from velm.benchmarks import resolve_card

    return resolve_card(benchmark).name


def preset(benchmark: str, name: str = "quick", *, method: str = "velm", seed: int = 0,
           card_name: str | None = None) -> TrainConfig:
    """The configuration of a preset: ``quick`` (small networks and budgets, minutes here) or ``paper`` (the
    artifact's hyper-parameters). ``card_name``: the card's name when ``benchmark`` does not resolve to a card
    by itself (a problem card given as an object)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    card = _card_name(benchmark) if card_name is None else card_name
    if name == "quick":
        sac = SACConfig(net_arch=(64, 64), batch_size=128, buffer_size=100_000, steps_per_epoch=20_000,
                        eval_every=4_000, eval_episodes=4, patience=2, learning_starts=400,
                        learning_rate=_PAPER_LR.get(card, 3e-4) if card != "lalo" else 3e-4)
        distill = DistillConfig.for_benchmark(card, max_iters=10, rollouts=50)
        return TrainConfig(benchmark=benchmark, method=method, preset=name, seed=seed, random_episodes=4,
                           real_episodes=14, episodes_per_epoch=5, verify_retries=1, max_epochs=6, sac=sac,
                           distill=distill)
    sac = SACConfig(learning_rate=_PAPER_LR.get(card, 3e-4))
    return TrainConfig(benchmark=benchmark, method=method, preset=name, seed=seed, random_episodes=4,
                       real_episodes=104, episodes_per_epoch=25, max_epochs=40, sac=sac,
                       distill=DistillConfig.for_benchmark(card))


#: chosen by the command's own arguments (the benchmark argument, --preset, --method, --seed), never by --set
_NOT_SETTABLE = ("benchmark", "preset", "method", "seed", "env")


def apply_overrides(cfg: TrainConfig, overrides: Mapping[str, Any]) -> TrainConfig:
    """Apply ``{"sac.learning_rate": "1e-4", "real_episodes": 30, "distill.reach.order": "5"}``: strings (from
    the CLI) are parsed as the field's type, other values checked against it; an unknown key names the valid
    keys of its section; every key and value is checked before the configuration is built."""
    fixed = sorted(k for k in overrides if k in _NOT_SETTABLE)
    if "env" in fixed:
        raise ConfigError("env cannot be overridden with a key: use --env (or env= of velm.train)")
    if fixed:
        raise ConfigError(f"{', '.join(fixed)} cannot be overridden with a key: use the benchmark argument, "
                          "--preset, --method and --seed (or the matching arguments of velm.train)")
    return configtree.override(cfg, overrides)


def resolve_run_card(cfg: TrainConfig) -> Any:
    """The run's card: the benchmark's card with ``cfg.card`` applied (and checked)."""
    from velm.benchmarks import resolve_card

    return cfg.card.apply(resolve_card(cfg.benchmark))
