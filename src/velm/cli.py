"""The ``velm`` command. Only this module (and the benchmark scripts) print."""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from velm.errors import VelmError

app = typer.Typer(help="velm: verified safe exploration in reinforcement learning.", no_args_is_help=True,
                  pretty_exceptions_enable=False)
bench_app = typer.Typer(help="Benchmark scripts that print tables (speed, precision).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
import shutil

# tables are wide: never squeeze them below 130 columns, even when the output is not a terminal
console = Console(width=max(130, shutil.get_terminal_size((130, 40)).columns))


def _fail(exc: Exception) -> None:
    console.print(f"[bold red]error:[/] {exc}")
    raise typer.Exit(code=2)


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details.")) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


@app.command()
def envs() -> None:
    """List the built-in benchmarks."""
    from velm.benchmarks import card, gym_id, names

    table = Table(title="velm benchmarks")
    for col in ("name", "gym id", "state", "action", "dt", "H", "safety formula"):
        table.add_column(col)
    for name in names():
        c = card(name)
        table.add_row(name, gym_id(name), f"{c.n_state} ({', '.join(c.state_names)})",
                      f"{c.n_action} ({', '.join(c.action_names)})", f"{c.dt:g}", str(c.horizon), " ".join(c.spec.split()))
    console.print(table)


@app.command()
def rollout(
    benchmark: str = typer.Argument(..., help="A built-in name (see `velm envs`) or a card file (.yaml/.toml/.json)."),
    policy: str = typer.Option("random", help="random | zero"),
    episodes: int = typer.Option(5, min=1),
    seed: int = typer.Option(0),
) -> None:
    """Run episodes with a fixed policy in the real environment and report return and unsafe steps."""
    from velm.benchmarks import make

    try:
        if policy not in ("random", "zero"):
            raise VelmError(f"unknown policy {policy!r}: use random or zero")
        env = make(benchmark)
        rng = np.random.default_rng(seed)
        returns, unsafe = [], []
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console, transient=True) as progress:
            task = progress.add_task(f"{env.unwrapped.card.name} ({policy})", total=episodes)
            for ep in range(episodes):
                s, _ = env.reset(seed=seed + ep)
                ret, bad, done = 0.0, 0, False
                while not done:
                    if policy == "random":
                        a = rng.uniform(env.action_space.low, env.action_space.high)
                    else:
                        a = np.zeros(env.action_space.shape)
                    s, r, term, trunc, info = env.step(a)
                    ret += r
                    bad += int(info["unsafe"])
                    done = term or trunc
                returns.append(ret)
                unsafe.append(bad)
                progress.advance(task)
    except VelmError as exc:
        _fail(exc)
    table = Table(title=f"{benchmark}: {episodes} episodes, policy {policy}, seed {seed}")
    for col in ("episode", "return", "unsafe steps"):
        table.add_column(col, justify="right")
    for i, (r, u) in enumerate(zip(returns, unsafe)):
        table.add_row(str(i), f"{r:.3f}", str(u))
    table.add_row("mean", f"{np.mean(returns):.3f}", f"{np.mean(unsafe):.1f}", style="bold")
    console.print(table)


def _methods_help() -> str:
    from velm.train.methods import describe

    return describe()


@app.command()
def train(
    benchmark: Optional[str] = typer.Argument(None, help="A built-in name or a card file (default pendulum)."),
    env: Optional[str] = typer.Option(None, "--env", help="Your own environment (with --problem): "
                                      "package.module:function, path/to/file.py:function or a Gymnasium id "
                                      "such as Pendulum-v1."),
    problem: Optional[str] = typer.Option(None, "--problem", help="The problem card (no dynamics) of --env."),
    preset: Optional[str] = typer.Option(None, help="quick | paper (default quick)"),
    seed: Optional[int] = typer.Option(None, help="Default 0."),
    method: Optional[str] = typer.Option(None, help=_methods_help() + " (default velm)"),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: --set real_episodes=30 --set sac.learning_rate=1e-4"),
    out: str = typer.Option("runs", help="Directory under which the run directory is created."),
    resume: Optional[str] = typer.Option(None, help="Continue the run in this directory from its last checkpoint."),
    tensorboard: Optional[str] = typer.Option(None, help="Log SB3's and the safety scalars for TensorBoard under "
                                              "this directory (same as --set tensorboard=DIR)."),
) -> None:
    """Train with verified safe exploration (or the SAC baseline) and write a run directory.

    Your own environment: velm train --env examples/gym_envs.py:pendulum_angle --problem
    examples/gym_pendulum_angle.yaml"""
    from velm.train import TrainConfig, train as run_train
    from velm.train.driver import check_resume, configure_run
    from velm.train.rundir import RunDir

    overrides = {}
    for item in set_:
        if "=" not in item:
            _fail(VelmError(f"--set expects key=value, got {item!r}"))
        k, v = item.split("=", 1)
        overrides[k.strip()] = v.strip()
    if tensorboard is not None:
        overrides["tensorboard"] = tensorboard
    try:   # every key, value and argument checked before anything is shown or run
        if resume is None:
            configure_run(benchmark, preset, seed, method, overrides, problem=problem, env=env)
        else:
            if problem is not None:
                raise VelmError("a resumed run keeps its saved problem card: drop --problem")
            rd = RunDir.open(resume)
            check_resume(TrainConfig.from_dict(rd.read_config()["config"]),
                         {"benchmark": benchmark, "preset": preset, "seed": seed, "method": method}, overrides, rd.path)
    except VelmError as exc:
        _fail(exc)
    counters = {"unsafe": 0, "episodes": 0, "epoch": 0, "phase": "start"}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[status]}"), console=console) as progress:
        task = progress.add_task(f"{benchmark or problem or resume} ({method or 'saved method'})", total=None,
                                 status="")

        def on_event(e: dict) -> None:
            if e["kind"] == "episode":
                counters["episodes"] = e["episode"] + 1
                counters["unsafe"] = e["cumulative_unsafe_steps"]
                progress.update(task, total=e["budget"], completed=counters["episodes"])
            elif e["kind"] == "phase":
                counters["phase"], counters["epoch"] = e["phase"], e["epoch"]
            elif e["kind"] == "sac":
                counters["phase"] = f"network {e['steps']}/{e['of']} (model return {e['return']:.1f})"
            progress.update(task, status=f"epoch {counters['epoch']} · {counters['phase']} · "
                                         f"unsafe steps {counters['unsafe']}")

        try:
            result = run_train(benchmark, preset, seed, method=method, out=out, resume=resume, progress=on_event,
                               overrides=overrides, env=env, problem=problem)
        except VelmError as exc:
            _fail(exc)
    s = result.summary
    table = Table(title=f"velm train {s['benchmark']} — method {s['method']}, preset {s['preset']}, seed {s['seed']}")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    rows = [
        ("real episodes", s["real_episodes"]),
        ("unsafe steps, random phase (epoch 0)", s["unsafe_random_phase"]),
        ("unsafe steps after epoch 0 (sac: all its episodes)", s["unsafe_after_random"]),
        ("unsafe steps in total", s["unsafe_total"]),
        ("final return (mean of the last epoch's real episodes)", s["final_return"]),
        ("shield intervention rate", s["intervention_rate"] if s["intervention_rate"] is not None else "n/a"),
        ("real transitions outside the model's F", s["model_outside"]),
        ("Theorem 1: P(episode safe) >= (1 - delta_M)^H, last model",
         f"{s['theorem1_bound']:.4g} (delta_M {s['delta_model']:.3g})" if s.get("theorem1_bound") is not None
         else "n/a"),
        ("epochs verified / failed", f"{s['verified_epochs']} / {s['failed_epochs']}"),
        ("seconds: model / network / shield",
         f"{s['model_seconds']:.1f} / {s['network_seconds']:.1f} / {s['shield_seconds']:.1f}"),
        ("run directory", str(result.path)),
    ]
    if s.get("stop_reason"):
        rows.insert(0, ("stopped early", s["stop_reason"]))
    for k, v in rows:
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    console.print(table)


@app.command()
def experiment(
    grid: str = typer.Argument(..., help="A grid YAML: benchmarks, seeds, methods, preset, overrides, backend."),
    out: str = typer.Option("experiments", help="The experiment directory is created under this one."),
    backend: Optional[str] = typer.Option(None, help="local | ray (default: the grid's, else local)"),
    workers: Optional[int] = typer.Option(None, help="Parallel runs (default: the number of cores)."),
    no_report: bool = typer.Option(False, "--no-report", help="Do not write the report at the end."),
) -> None:
    """Run a grid of benchmarks × seeds × methods (resumable: finished cells are never re-run)."""
    from velm.experiments import load_grid, report, run

    try:
        g = load_grid(grid)
    except VelmError as exc:
        _fail(exc)
    total = len(g.cells())
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[status]}"), console=console) as progress:
        task = progress.add_task(f"grid {g.name}", total=total, status="")

        def on_event(e: dict) -> None:
            eta = e.get("eta_seconds")
            eta_s = f" · about {eta / 60:.1f} min left" if eta else ""
            progress.update(task, completed=e["done"] + e["failed"],
                            status=f"running {e['running']} · failed {e['failed']}{eta_s}")

        try:
            result = run(g, out, backend=backend, workers=workers, progress=on_event)
        except VelmError as exc:
            _fail(exc)
    table = Table(title=f"experiment {g.name}: {total} cells in {result.seconds / 60:.1f} min")
    for col in ("cell", "status", "attempts", "seconds"):
        table.add_column(col)
    for o in result.outcomes:
        table.add_row(o.id, o.status, str(o.attempts), f"{o.seconds:.0f}")
    console.print(table)
    for o in result.failed:
        console.print(f"[red]{o.id}[/]: {o.error.splitlines()[0] if o.error else 'failed'}")
    if not no_report:
        try:
            path = report(result.path)
            console.print(f"report: {path}")
        except VelmError as exc:
            _fail(exc)


@app.command("plot")
def plot_cmd(
    run_dir: str = typer.Argument(..., help="A run directory."),
    epoch: Optional[int] = typer.Option(None, "--epoch", help="Only this epoch (default: every epoch)."),
) -> None:
    """Draw the verified sets, shielded real trajectories, interventions and the unsafe set of a run's epochs."""
    from velm.train.plots import plot_run_dir

    try:
        paths = plot_run_dir(run_dir, epoch)
    except VelmError as exc:
        _fail(exc)
    for p in paths:
        console.print(str(p), markup=False)


@app.command("eval")
def eval_cmd(
    run_dir: str = typer.Argument(..., help="A run directory (velm train prints it)."),
    episodes: Optional[int] = typer.Option(None, min=1, help="Default: as many as the run's last epoch played."),
    seed: Optional[int] = typer.Option(None, help="Episode i resets with seed S+i (default: the seed of the first "
                                       "episode of the run's last epoch, which replays that epoch)."),
    unshielded: bool = typer.Option(False, "--unshielded", help="Play the agent's own actions, without the shield."),
    epoch: Optional[int] = typer.Option(None, help="Use this epoch's shield (default: the last epoch's)."),
    env: Optional[str] = typer.Option(None, "--env", help="The environment of a problem-card run (default: the "
                                      "SPEC saved with the run)."),
) -> None:
    """Run a trained run's policy (shielded as in training) in the real environment and summarise its episodes."""
    from velm.deploy import evaluate

    try:
        r = evaluate(run_dir, episodes, seed, unshielded, env=env, epoch=epoch)
    except VelmError as exc:
        _fail(exc)
    how = f"shield of epoch {r.shield_epoch}" if r.shielded else "unshielded"
    table = Table(title=f"velm eval {run_dir} — method {r.method}, {how}")
    for col in ("episode", "seed", "return", "unsafe steps", "interventions", "model outside"):
        table.add_column(col, justify="right")
    for i, e in enumerate(r.episodes):
        table.add_row(str(i), str(e.seed), f"{e.ret:.4f}", str(e.unsafe_steps), f"{e.interventions}/{e.steps}",
                      str(e.model_outside))
    console.print(table)
    summary = Table(title="summary")
    summary.add_column("quantity")
    summary.add_column("value", justify="right")
    replay = f" (the run's epoch {r.replayed_epoch} again)" if r.replayed_epoch is not None else ""
    for k, v in (("episodes", f"{len(r.episodes)}, seeds {r.seeds[0]}..{r.seeds[-1]}{replay}"),
                 ("return mean ± std", f"{r.return_mean:.4f} ± {r.return_std:.4f}"),
                 ("unsafe steps (episodes with any)", f"{r.unsafe_steps} ({r.unsafe_episodes})"),
                 ("intervention rate", f"{r.intervention_rate:.4f} ({r.interventions} of {r.steps} steps)"),
                 ("states outside the model's F", str(r.model_outside)),
                 ("unproven fallback actions", str(r.unproven_fallbacks))):
        summary.add_row(k, v)
    console.print(summary)


@app.command("report")
def report_cmd(path: str = typer.Argument(..., help="An experiment directory.")) -> None:
    """Aggregate an experiment into report.md, CSV tables and Figures 4 and 5."""
    from velm.experiments import report

    try:
        out = report(path)
    except VelmError as exc:
        _fail(exc)
    from rich.markdown import Markdown

    console.print(Markdown(out.read_text()))  # tables as tables; "[min, max]" is text, not markup
    console.print(f"report: {out}")


@bench_app.command("model")
def bench_model(
    benchmarks: list[str] = typer.Argument(None, help="Benchmark names (default: all ten)."),
    backend: str = typer.Option("both", help="sparse | operon | both"),
    episodes: int = typer.Option(4, help="Random episodes of data, as the paper does."),
    seed: int = typer.Option(0),
    operon_preset: str = typer.Option("default", help="default | medium | test"),
) -> None:
    """Model learning: seconds to fit, held-out NRMSE, eps, delta_M, expression size, open-loop error."""
    from velm.bench.model import bench_rows, format_rows
    from velm.model.config import LearnConfig, OperonConfig

    presets = {"default": OperonConfig, "medium": OperonConfig.medium_preset, "test": OperonConfig.test_preset}
    if operon_preset not in presets or backend not in ("sparse", "operon", "both"):
        _fail(VelmError("--backend is sparse|operon|both and --operon-preset default|medium|test"))
    backends = ("sparse", "operon") if backend == "both" else (backend,)
    try:
        rows = bench_rows(benchmarks or None, backends, episodes, seed, LearnConfig(operon=presets[operon_preset]()))
    except VelmError as exc:
        _fail(exc)
    console.print(format_rows(rows), markup=False)


@app.command("certificate")
def certificate_cmd(
    run_dir: str = typer.Argument(..., help="A run directory (holds certificates/epoch_<k>.json)."),
    check: bool = typer.Option(False, "--check", help="Also re-prove each certificate with the checker."),
) -> None:
    """List the certificates of a run: epoch, benchmark, horizon, coordinates, largest eps, delta_M."""
    from velm.certificate import check as check_cert, summaries

    try:
        rows = summaries(run_dir)
        table = Table(title=f"certificates of {run_dir}")
        for col in ("epoch", "benchmark", "H", "states", "coordinates", "eps max", "delta_M", "file") + \
                (("check", "seconds") if check else ()):
            table.add_column(col)
        for r in rows:
            cells = [str(r["epoch"]), r["benchmark"], str(r["horizon"]), str(r["states"]), r["coordinates"],
                     f"{r['eps_max']:.3g}", "" if r["delta"] is None else f"{r['delta']:.3g}", r["path"].name]
            if check:
                res = check_cert(r["path"])
                cells += ["re-proved" if res.ok else f"NOT re-proved: {res.claim}", f"{res.seconds:.2f}"]
            table.add_row(*cells)
    except VelmError as exc:
        _fail(exc)
    if not rows:
        console.print(f"{run_dir}: no certificates (certificates/epoch_<k>.json)")
        return
    console.print(table)


@app.command("check")
def check_cmd(cert: str = typer.Argument(..., help="A certificate file (certificates/epoch_<k>.json).")) -> None:
    """Re-prove every claim of a certificate with the independent checker; exit 0 only if all hold."""
    from velm.certificate import check as check_cert

    try:
        res = check_cert(cert)
    except VelmError as exc:
        _fail(exc)
    console.print(f"{cert}: {res.message} [{res.seconds:.2f} s]", markup=False)
    if not res.ok:
        raise typer.Exit(code=1)


@bench_app.command("reach")
def bench_reach(
    benchmarks: list[str] = typer.Argument(None, help="Benchmark names (default: all ten)."),
    orders: str = typer.Option("3,4,5", help="Taylor-model orders, comma-separated."),
    repeats: int = typer.Option(3, help="Timing repeats (the median is reported)."),
    mc_points: int = typer.Option(10_000, help="Monte-Carlo initial points for the hull."),
) -> None:
    """Reachability: ms per call, ms per controller in a batch of 21, enclosure / Monte-Carlo hull widths."""
    from velm.bench.reach import bench_rows, format_table

    try:
        ks = [int(k) for k in orders.split(",") if k.strip()]
        rows = bench_rows(benchmarks or None, ks, repeats=repeats, mc_points=mc_points)
    except (VelmError, ValueError) as exc:
        _fail(exc)
    console.print(format_table(rows), markup=False, soft_wrap=True)   # one table row per line


@bench_app.command("shield")
def bench_shield_cmd(
    benchmarks: list[str] = typer.Argument(None, help="Benchmark names (default: all ten)."),
    episodes: int = typer.Option(100, help="Shielded real episodes per benchmark."),
    seed: int = typer.Option(0),
    tubes: int = typer.Option(3, help="Tubes of the several-tubes columns (1: leave them out)."),
) -> None:
    """Distillation and shield: seconds to distil+verify, reach calls, intervention rate, unsafe steps, µs/step."""
    from velm.bench.shield import bench_shield, format_table

    try:
        rows = bench_shield(benchmarks or None, episodes, seed, tubes=tubes)
    except VelmError as exc:
        _fail(exc)
    console.print(format_table(rows), markup=False, soft_wrap=True)   # one table row per line


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
