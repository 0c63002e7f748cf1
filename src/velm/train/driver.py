"""``velm.train``: resolve the configuration, create (or reopen) the run directory, run the method's loop,
write the summary and the plots. Everything method-specific lives in :mod:`velm.train.methods`."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym

from velm.benchmarks import Card, card_from_dict, resolve_card
from velm.errors import ConfigError
from velm.train import methods
from velm.train.config import TrainConfig, apply_overrides, preset as make_preset, resolve_run_card
from velm.train.context import ProgressFn, RunContext
from velm.train.lock import DirectoryLock
from velm.train.rundir import RunDir
from velm.train.summary import summarize
from velm.train.userenv import EnvSource, describe_env, resolve_env

__all__ = ["train", "configure", "configure_run", "check_resume", "RunResult"]

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What a run leaves: its directory, the per-episode and per-epoch rows, and a summary."""

    path: Path
    config: TrainConfig
    metrics: list[dict]
    epochs: list[dict]
    summary: dict


def configure(benchmark: str | None = None, preset: str | None = None, seed: int | None = None,
              method: str | None = None, overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """The configuration of a new run: the preset's, then ``overrides``, every key and value checked (None:
    :class:`TrainConfig`'s default)."""
    cfg = make_preset(str(TrainConfig.benchmark if benchmark is None else benchmark),
                      TrainConfig.preset if preset is None else preset,
                      method=TrainConfig.method if method is None else method,
                      seed=TrainConfig.seed if seed is None else seed)
    return apply_overrides(cfg, overrides or {})


def configure_run(benchmark: str | None = None, preset: str | None = None, seed: int | None = None,
                  method: str | None = None, overrides: Mapping[str, Any] | None = None, *,
                  problem: str | Path | Card | None = None, env: EnvSource | None = None) -> tuple[TrainConfig, Card]:
    """The configuration and the card of a new run: a benchmark (its card simulates the dynamics), or a problem
    card (no dynamics) with the environment ``env`` that provides the transitions. Everything is checked
    here, before anything runs; the environment itself is created by :func:`train`."""
    if problem is None:
        if env is not None:
            raise ConfigError("an environment needs a problem card that states its observation names, action box, "
                              "initial box, horizon and safety formula: velm.train(env, problem='problem.yaml') or "
                              "velm train --env SPEC --problem problem.yaml (see docs/cards.md, 'Problem cards')")
        cfg = configure(benchmark, preset, seed, method, overrides)
        card = resolve_run_card(cfg)
        if not card.has_dynamics:
            raise ConfigError(f"{card.name!r} is a problem card without dynamics: give the environment that provides "
                              f"its transitions (velm train --env SPEC --problem {cfg.benchmark}, or "
                              "velm.train(env, problem=...))")
        return cfg, card
    if benchmark is not None:
        raise ConfigError(f"give either a benchmark ({benchmark!r}) or an environment with its problem card, not both")
    if env is None:
        raise ConfigError("a problem card has no dynamics: give the environment that provides its transitions "
                          "(velm.train(env, problem=...), velm train --env SPEC --problem FILE)")
    base = resolve_card(problem)
    if base.has_dynamics:
        raise ConfigError(
            f"{base.name!r} is a card with dynamics, which velm simulates itself: train it without an environment "
            f"(velm train {problem if not isinstance(problem, Card) else base.name}); a problem card for an "
            "environment has no 'dynamics' field (see docs/cards.md, 'Problem cards')")
    name = str(problem) if not isinstance(problem, Card) else base.name
    cfg = make_preset(name, TrainConfig.preset if preset is None else preset,
                      method=TrainConfig.method if method is None else method,
                      seed=TrainConfig.seed if seed is None else seed, card_name=base.name)
    cfg = apply_overrides(replace(cfg, env=env if isinstance(env, str) else ""), overrides or {})
    return cfg, cfg.card.apply(base)


def problem_env(card: Card, env: EnvSource) -> gym.Env:
    """The real environment of a problem run: the user's environment seen through the problem card."""
    from velm.benchmarks.gym_env import ProblemEnv

    return ProblemEnv(resolve_env(env), card)


def _resume_env(cfg: TrainConfig, card: Card, env: EnvSource | None, path: Path) -> gym.Env | None:
    """The real environment of a resumed run (None: the card's own dynamics)."""
    if card.has_dynamics:
        if env is not None:
            raise ConfigError(f"{path} trains the card {card.name!r} on its own dynamics; it takes no environment")
        return None
    if env is None:
        if not cfg.env:
            raise ConfigError(f"{path} trains the problem card {card.name!r} on an environment that was given as a "
                              "Python object; pass it again to resume: velm.train(env, resume=...)")
        env = cfg.env
    elif isinstance(env, str) and cfg.env and env != cfg.env:
        raise ConfigError(f"{path} holds a run on the environment {cfg.env!r}; it cannot be resumed on {env!r}")
    return problem_env(card, env)


def check_resume(cfg: TrainConfig, given: Mapping[str, Any], overrides: Mapping[str, Any], path: Path) -> None:
    """A resumed run keeps its saved configuration ``cfg``: arguments (``given``: benchmark, preset, seed,
    method; None = not given) or overrides that say otherwise are an error, never silently ignored."""
    differ = {k: v for k, v in given.items() if v is not None and v != getattr(cfg, k)}
    if differ:
        saved = ", ".join(f"{k}={getattr(cfg, k)!r}" for k in differ)
        raise ConfigError(f"{path} holds a run with {saved}; it cannot be resumed as "
                          f"{', '.join(f'{k}={v!r}' for k, v in differ.items())} (start a new run instead)")
    if overrides:
        raise ConfigError(f"a resumed run keeps its saved configuration; drop the overrides {sorted(overrides)} "
                          "(or start a new run)")


def train(benchmark: str | EnvSource | None = None, preset: str | None = None, seed: int | None = None, *,
          env: EnvSource | None = None, problem: str | Path | Card | None = None, method: str | None = None,
          out: str | Path = "runs", resume: str | Path | None = None, progress: ProgressFn | None = None,
          plots: bool = True, run_dir: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
          **more_overrides: Any) -> RunResult:
    """Run a training method (``method``: see :func:`velm.train.methods.names`) and return its rows and summary.

    Your own environment: ``train(env, problem="problem.yaml")`` (or ``env=``), where ``env`` is a
    ``gymnasium.Env``, a function of no arguments returning one, or a SPEC string (``package.module:function``,
    ``path/to/file.py:function``, a registered Gymnasium id); ``problem`` is a problem card (no dynamics, see
    docs/cards.md). velm learns the model from the environment's transitions only. A SPEC is saved in
    config.json and a resume re-creates the environment from it; an environment given as an object must be
    passed again to resume.

    ``benchmark``, ``preset``, ``seed`` and ``method`` default to :class:`TrainConfig`'s (pendulum, quick, 0,
    velm) for a new run; a resumed run uses its saved ones, and an argument that differs from them is an error.

    ``overrides`` (and keyword arguments) are dotted config keys (``real_episodes=30``,
    ``overrides={"sac.steps_per_epoch": 500}``), checked and applied by :func:`velm.train.config.apply_overrides`
    before anything runs. With ``resume`` the run in that directory continues from its last
    checkpoint (its saved config is used). With ``run_dir`` the run is created at exactly that path, or resumed
    there if it already holds a run (this is how an experiment grid names its cells). The run directory is
    locked while the run writes it: a second process on the same directory gets a ConfigError.
    """
    overrides = {**(overrides or {}), **more_overrides}
    if benchmark is not None and not isinstance(benchmark, (str, Path, Card)):   # train(env, problem=...)
        if env is not None:
            raise ConfigError("the environment is given twice (as the first argument and as env=)")
        benchmark, env = None, benchmark
    elif problem is not None and env is None and isinstance(benchmark, str):   # train("Pendulum-v1", problem=...)
        benchmark, env = None, benchmark
    if resume is None and run_dir is not None and (Path(run_dir) / "config.json").is_file():
        resume = run_dir
    if resume is not None:
        rd = RunDir.open(resume)
        with DirectoryLock(rd.path, "run directory"):
            saved = rd.read_config()
            cfg = TrainConfig.from_dict(saved["config"])
            if run_dir is None:   # an experiment cell resumes with the grid's (unchanged) settings
                given = {"benchmark": benchmark, "preset": preset, "seed": seed, "method": method}
                check_resume(cfg, given, overrides, rd.path)
                if problem is not None:
                    raise ConfigError("a resumed run keeps its saved problem card: drop problem= / --problem")
            card = card_from_dict(saved["card"])  # the card as it was, even if its file changed or moved
            real_env = _resume_env(cfg, card, env, rd.path)
            return _run(cfg, card, rd, progress, plots, resume=True, env=real_env)
    cfg, card = configure_run(benchmark, preset, seed, method, overrides, problem=problem, env=env)
    real_env = problem_env(card, env) if env is not None else None   # before the run directory: errors leave none
    label = f"{card.name}-{cfg.method}-s{cfg.seed}"
    rd = RunDir.create_at(run_dir) if run_dir is not None else RunDir.create(out, label)
    with DirectoryLock(rd.path, "run directory"):
        rd.write_config(cfg.to_dict(), {"card": card.to_dict()})
        start = {} if env is None else {"env": describe_env(env)}
        rd.event("start", benchmark=card.name, method=cfg.method, seed=cfg.seed, preset=cfg.preset, **start)
        return _run(cfg, card, rd, progress, plots, resume=False, env=real_env)


def _run(cfg: TrainConfig, card: Any, rd: RunDir, progress: ProgressFn | None, plots: bool,
         resume: bool, env: gym.Env | None = None) -> RunResult:
    """Run (or continue) the method in ``rd`` (on ``env``, or the card's own dynamics), then write the summary
    and the plots."""
    run = methods.get(cfg.method)(RunContext(cfg, card, rd, progress, env=env))
    if resume:
        run.resume()
    ctx = run.ctx
    try:
        if not ctx.state.finished:
            run.run()
            ctx.state.finished = True
            run.checkpoint()
    finally:
        ctx.close()
    summary = summarize(rd, cfg, shielded=run.shielded, stop_reason=ctx.state.stop_reason)
    rd.write_json("summary.json", summary)
    if plots:
        from velm.train.plots import plot_run

        try:
            plot_run(rd, ctx.cfg, ctx.card)
        except Exception as exc:  # a plot must never lose the results of a finished run
            log.warning("plotting failed: %s", exc)
            rd.event("plot_failed", error=str(exc))
    rd.event("finished", **summary)
    return RunResult(rd.path, cfg, rd.rows("metrics.csv"), rd.rows("epochs.csv"), summary)
