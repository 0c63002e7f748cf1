"""``velm.train``: resolve the configuration, create (or reopen) the run directory, run the method's loop,
write the summary and the plots. Everything method-specific lives in :mod:`velm.train.methods`."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from velm.benchmarks import card_from_dict
from velm.errors import ConfigError
from velm.train import methods
from velm.train.config import TrainConfig, apply_overrides, preset as make_preset, resolve_run_card
from velm.train.context import ProgressFn, RunContext
from velm.train.lock import DirectoryLock
from velm.train.rundir import RunDir
from velm.train.summary import summarize

__all__ = ["train", "configure", "check_resume", "RunResult"]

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


def train(benchmark: str | None = None, preset: str | None = None, seed: int | None = None, *,
          method: str | None = None, out: str | Path = "runs", resume: str | Path | None = None, progress: ProgressFn | None = None,
          plots: bool = True, run_dir: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
          **more_overrides: Any) -> RunResult:
    """Run a training method (``method``: see :func:`velm.train.methods.names`) and return its rows and summary.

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
            card = card_from_dict(saved["card"])  # the card as it was, even if its file changed or moved
            return _run(cfg, card, rd, progress, plots, resume=True)
    cfg = configure(benchmark, preset, seed, method, overrides)
    card = resolve_run_card(cfg)
    label = f"{card.name}-{cfg.method}-s{cfg.seed}"
    rd = RunDir.create_at(run_dir) if run_dir is not None else RunDir.create(out, label)
    with DirectoryLock(rd.path, "run directory"):
        rd.write_config(cfg.to_dict(), {"card": card.to_dict()})
        rd.event("start", benchmark=card.name, method=cfg.method, seed=cfg.seed, preset=cfg.preset)
        return _run(cfg, card, rd, progress, plots, resume=False)


def _run(cfg: TrainConfig, card: Any, rd: RunDir, progress: ProgressFn | None, plots: bool,
         resume: bool) -> RunResult:
    """Run (or continue) the method in ``rd``, then write the summary and the plots."""
    run = methods.get(cfg.method)(RunContext(cfg, card, rd, progress))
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
