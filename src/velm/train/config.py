"""Typed training configuration with per-benchmark presets and ``key=value`` overrides."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Mapping

from velm.errors import ConfigError
from velm.train import methods

__all__ = ["SACConfig", "TrainConfig", "preset", "apply_overrides", "PRESETS"]


@dataclass(frozen=True)
class SACConfig:
    """stable-baselines3 SAC settings (the artifact's, shared/benchmarks.md, scaled down in ``quick``)."""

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

    def __post_init__(self) -> None:
        if not self.net_arch or any(h < 1 for h in self.net_arch):
            raise ConfigError(f"sac.net_arch must be positive layer sizes, got {self.net_arch}")
        for k in ("learning_rate", "batch_size", "buffer_size", "n_envs", "steps_per_epoch", "eval_every",
                  "eval_episodes"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"sac.{k} must be positive, got {getattr(self, k)}")
        if self.patience < 1:
            raise ConfigError("sac.patience must be at least 1")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run of Algorithm 1 (``method='velm'``) or of the SAC baseline (``method='sac'``) needs."""

    benchmark: str = "pendulum"
    method: str = "velm"                 #: "velm" (shielded, Algorithm 1) or "sac" (unshielded, real env)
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
    order: int = 4                       #: Taylor-model order (raised by one on a retry, up to max_order)
    max_order: int = 5
    sac: SACConfig = field(default_factory=SACConfig)
    distill: dict = field(default_factory=dict)   #: overrides of velm.control.DistillConfig
    model: dict = field(default_factory=dict)     #: overrides of velm.model.LearnConfig
    card: dict = field(default_factory=dict)      #: overrides of the benchmark card (e.g. horizon)
    torch_threads: int = 1

    def __post_init__(self) -> None:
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
        if self.episodes_per_epoch < 1 or self.max_epochs < 1 or self.verify_retries < 0:
            raise ConfigError("episodes_per_epoch and max_epochs must be positive, verify_retries >= 0")
        if not 1 <= self.order <= self.max_order:
            raise ConfigError(f"need 1 <= order <= max_order, got order={self.order}, max_order={self.max_order}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sac"]["net_arch"] = list(self.sac.net_arch)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        d = dict(d)
        sac = dict(d.pop("sac", {}) or {})
        if "net_arch" in sac:
            sac["net_arch"] = tuple(sac["net_arch"])
        known = {f.name for f in fields(cls)}
        bad = set(d) - known
        if bad:
            raise ConfigError(f"unknown config key(s) {sorted(bad)}")
        return cls(**d, sac=SACConfig(**sac))


# per-benchmark settings of the artifact (shared/benchmarks.md), used by the paper preset
_PAPER_LR = {"cartpole": 1e-4, "cartpole_move": 1e-4, "cartpole_swing": 1e-4, "lalo": 1e-6}

PRESETS = ("quick", "paper")


def preset(benchmark: str, name: str = "quick", *, method: str = "velm", seed: int = 0) -> TrainConfig:
    """The configuration of a preset: ``quick`` (small networks and budgets, minutes here) or ``paper`` (the
    artifact's hyper-parameters)."""
    if name == "quick":
        sac = SACConfig(net_arch=(64, 64), batch_size=128, buffer_size=100_000, steps_per_epoch=20_000,
                        eval_every=4_000, eval_episodes=4, patience=2, learning_starts=400,
                        learning_rate=_PAPER_LR.get(benchmark, 3e-4) if benchmark != "lalo" else 3e-4)
        return TrainConfig(benchmark=benchmark, method=method, preset=name, seed=seed, random_episodes=4,
                           real_episodes=14, episodes_per_epoch=5, verify_retries=1, max_epochs=6, sac=sac,
                           distill={"max_iters": 10, "max_seconds": 60.0, "rollouts": 50})
    if name == "paper":
        sac = SACConfig(learning_rate=_PAPER_LR.get(benchmark, 3e-4))
        return TrainConfig(benchmark=benchmark, method=method, preset=name, seed=seed, random_episodes=4,
                           real_episodes=104, episodes_per_epoch=25, max_epochs=40, sac=sac)
    raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")


def _coerce(text: str, current: Any, key: str) -> Any:
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected true/false, got {text!r}")
    try:
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
    except ValueError as exc:
        raise ConfigError(f"{key}: expected a {type(current).__name__}, got {text!r}") from exc
    if isinstance(current, tuple):
        try:
            return tuple(int(x) for x in text.strip("()[]").split(",") if x.strip())
        except ValueError as exc:
            raise ConfigError(f"{key}: expected comma-separated integers, got {text!r}") from exc
    return text


def _number_or_text(text: str) -> Any:
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text


def apply_overrides(cfg: TrainConfig, overrides: Mapping[str, Any]) -> TrainConfig:
    """Apply ``{"sac.learning_rate": "1e-4", "real_episodes": 30, "distill.max_iters": "50"}`` (strings from the
    CLI are converted to the field's type; unknown keys are errors)."""
    top: dict[str, Any] = {}
    sac: dict[str, Any] = {}
    distill = dict(cfg.distill)
    model = dict(cfg.model)
    card = dict(cfg.card)
    sac_fields = {f.name: getattr(cfg.sac, f.name) for f in fields(SACConfig)}
    top_fields = {f.name: getattr(cfg, f.name) for f in fields(TrainConfig)}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if head == "sac" and rest:
            if rest not in sac_fields:
                raise ConfigError(f"unknown key {key!r}; sac keys: {', '.join(sorted(sac_fields))}")
            if isinstance(value, str):
                sac[rest] = _coerce(value, sac_fields[rest], key)
            else:
                sac[rest] = tuple(value) if isinstance(value, list) else value
        elif head in ("distill", "model", "card") and rest:
            target = {"distill": distill, "model": model, "card": card}[head]
            target[rest] = _number_or_text(value) if isinstance(value, str) else value
        elif not rest and head in top_fields and head not in ("sac", "distill", "model", "card"):
            top[head] = _coerce(value, top_fields[head], key) if isinstance(value, str) else value
        else:
            raise ConfigError(
                f"unknown key {key!r}; top-level keys: {', '.join(sorted(k for k in top_fields if k not in ('sac', 'distill', 'model', 'card')))},"
                " or sac.<key>, distill.<key>, model.<key>, card.<field>"
            )
    try:
        return replace(cfg, **top, sac=replace(cfg.sac, **sac), distill=distill, model=model, card=card)
    except TypeError as exc:
        raise ConfigError(str(exc)) from exc
