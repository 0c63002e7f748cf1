"""``velm report``: aggregate an experiment across seeds into report.md, CSV tables and the paper's figures.

Aggregation is over seeds: mean with the min-max range (the paper's Figures 4-5 shade min-max over 5 seeds).
Curves are indexed by real episodes only (model episodes never enter metrics.csv).
"""

from __future__ import annotations

import csv
import json
import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from velm.errors import ConfigError
from velm.experiments.epoch_table import goal_lines, verification_lines, verification_rows

__all__ = ["report", "episode_index_problems", "PAPER_TABLE1", "PAPER_TABLE2"]

log = logging.getLogger(__name__)

#: shared/benchmarks.md: the paper's Table 1 (VELM / SPICE intervention rates)
PAPER_TABLE1 = {"pendulum": (0.07, 0.00), "acc": (0.23, 0.78), "obstacle": (0.11, 0.70),
                "obstacle_mid": (0.26, 0.34), "road_2d": (0.03, 0.18), "car_racing": (0.17, 0.44),
                "cartpole": (0.12, 0.81), "cartpole_move": (0.16, 0.55), "cartpole_swing": (0.01, 0.78),
                "lalo": (0.49, 0.79)}
#: the paper's Table 2 (model / network / shield seconds)
PAPER_TABLE2 = {"pendulum": (6.4, 184, 17.1), "acc": (490, 616, 57), "obstacle": (18.6, 657, 33.3),
                "obstacle_mid": (47.7, 662, 437), "road_2d": (19.8, 884, 62), "car_racing": (41.2, 648, 209),
                "cartpole": (21.0, 578, 177), "cartpole_move": (13.3, 302, 385),
                "cartpole_swing": (13.2, 311, 10.5), "lalo": (47.8, 302, 808)}
#: the artifact's shielded-episode returns
ARTIFACT_RETURNS = {"pendulum": -2.36, "acc": 530, "obstacle": -654, "obstacle_mid": -1030, "road_2d": -2268,
                    "car_racing": -2478, "cartpole": -20.1, "cartpole_move": 0.080, "cartpole_swing": 0.00083,
                    "lalo": -133}


@dataclass
class _Cell:
    benchmark: str
    method: str
    seed: int
    metrics: list[dict]
    epochs: list[dict]
    summary: dict
    name: str = ""
    shield_us: float | None = None     # mean wall microseconds per real step inside the shield (None: no shield)


def episode_index_problems(metrics: list[dict]) -> str:
    """What is wrong with the episode indices of a run's metrics rows ('' when they are 0, 1, ..., n-1)."""
    try:
        idx = [int(m["episode"]) for m in metrics]
    except (KeyError, TypeError, ValueError):
        return "its episode column is missing or not integer"
    if idx == list(range(len(idx))):
        return ""
    dup = sorted(k for k, n in Counter(idx).items() if n > 1)
    missing = sorted(set(range(max(idx, default=-1) + 1)) - set(idx))
    parts = []
    if dup:
        parts.append(f"duplicated episode indices {dup[:10]}")
    if missing:
        parts.append(f"missing episode indices {missing[:10]}")
    if not parts:
        parts.append("episode indices out of order")
    return ", ".join(parts) + f" ({len(idx)} rows)"


#: the columns and summary keys the report reads (a cell without them cannot be reported on)
_METRIC_COLUMNS = ("episode", "return", "unsafe_steps", "cumulative_unsafe_steps", "interventions", "steps")
_SUMMARY_KEYS = ("final_return", "unsafe_random_phase", "unsafe_after_random", "intervention_rate",
                 "model_seconds", "network_seconds", "shield_seconds", "verified_epochs", "failed_epochs",
                 "model_outside")


def _load_cell(d: Path) -> _Cell:
    """One finished cell, its files checked; ValueError (with the reason) when one is unreadable."""
    try:
        cfg = json.loads((d / "config.json").read_text())
        summary = json.loads((d / "summary.json").read_text())
        with open(d / "metrics.csv", newline="") as f:
            metrics = list(csv.DictReader(f))
        with open(d / "epochs.csv", newline="") as f:
            epochs = list(csv.DictReader(f))
        cell = _Cell(str(cfg["card"]["name"]), str(cfg["config"]["method"]), int(cfg["config"]["seed"]), metrics,
                     epochs, summary, d.name)
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, csv.Error) as exc:
        raise ValueError(f"unreadable ({type(exc).__name__}: {str(exc)[:120]})") from exc
    cell.shield_us = _shield_us(d / "events.jsonl")
    missing = [k for k in _SUMMARY_KEYS if not isinstance(summary, dict) or k not in summary]
    if missing:
        raise ValueError(f"summary.json lacks {missing}")
    for i, m in enumerate(metrics):
        try:
            [float(m[k]) for k in _METRIC_COLUMNS]
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"metrics.csv row {i + 1} lacks a number in one of {list(_METRIC_COLUMNS)}") from None
    return cell


def _shield_us(events: Path) -> float | None:
    """Mean microseconds per shielded real step over a run's ``shield_stats`` events (velm's shield and SPICE's
    write the same keys); None when the run has none (an unshielded method) or the file is unreadable."""
    steps = us = 0.0
    try:
        for line in events.read_text().splitlines():
            if '"shield_stats"' not in line:
                continue
            e = json.loads(line)
            if e.get("event") == "shield_stats" and e.get("steps"):
                steps += float(e["steps"])
                us += float(e["steps"]) * float(e["mean_step_us"])
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError):
        return None
    return us / steps if steps else None


def _read(path: Path) -> tuple[list[_Cell], list[str]]:
    """The finished cells, and one line per finished cell whose files could not be read (left out)."""
    cells, bad = [], []
    for d in sorted((path / "cells").glob("*")):
        if not (d / "summary.json").is_file():
            continue
        try:
            cells.append(_load_cell(d))
        except ValueError as exc:
            bad.append(f"cell {d.name}: {exc}")
    return cells, bad


def _curves(cells: list[_Cell], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max over seeds of a per-episode column at each episode that some seed reached, and the
    number of seeds behind each point (a run that stopped early contributes only its own episodes)."""
    series = [np.array([float(m[key]) for m in c.metrics]) for c in cells]
    n = max(len(s) for s in series)
    stack = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        stack[i, :len(s)] = s
    count = np.sum(np.isfinite(stack), axis=0)
    return np.arange(n), np.nanmean(stack, 0), np.nanmin(stack, 0), np.nanmax(stack, 0), count


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _mean_range(values: list[float]) -> str:
    vals = [v for v in values if v is not None]
    if not vals:
        return "–"
    if len(vals) == 1:
        return _fmt(float(vals[0]))
    return f"{_fmt(float(np.mean(vals)))} [{_fmt(float(np.min(vals)))}, {_fmt(float(np.max(vals)))}]"


#: line styles per method: the first method drawn wide and light, the later ones narrower on top, so a curve
#: that lies on another stays visible
_STYLES = [("#1f77b4", 2.6, "-"), ("#d62728", 1.4, (0, (5, 2))), ("#2ca02c", 1.2, (0, (1, 1.5))),
           ("#9467bd", 1.2, (0, (6, 2, 1, 2))), ("#8c564b", 1.0, "-")]


def _figure(groups: dict[str, dict[str, list[_Cell]]], key: str, ylabel: str, out: Path, title: str,
            subtitle: str, methods: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    names = list(groups)
    cols = min(5, len(names))
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(max(3.6 * cols, 7.5), 2.9 * rows + 0.9), dpi=110, squeeze=False)
    style = {m: _STYLES[k % len(_STYLES)] for k, m in enumerate(methods)}
    for ax, b in zip(axes.flat, names):
        for z, method in enumerate(methods):
            cells = groups[b].get(method)
            if not cells:
                continue
            x, mean, lo, hi, count = _curves(cells, key)
            c, lw, ls = style[method]
            full = count == len(cells)
            k = int(np.argmin(full)) if not full.all() else len(x)   # first episode some seed did not reach
            ax.fill_between(x, lo, hi, color=c, alpha=0.15, lw=0, zorder=1 + z)
            ax.plot(x[:k], mean[:k], color=c, lw=lw, ls=ls, zorder=10 + z)
            if k < len(x):   # faded: fewer seeds (a run stopped early)
                ax.plot(x[max(k - 1, 0):], mean[max(k - 1, 0):], color=c, lw=lw, ls=ls, alpha=0.35, zorder=10 + z)
        ax.set_title(b, fontsize=10)
        ax.set_xlabel("real episodes", fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.set_axis_off()
    handles = [Line2D([], [], color=style[m][0], lw=style[m][1], ls=style[m][2], label=m) for m in methods]
    fig.legend(handles=handles, loc="lower center", ncol=len(methods), frameon=False, fontsize=9)
    fig.suptitle(title, fontsize=11)
    fig.text(0.5, 1.0 - 0.42 / fig.get_figheight(), subtitle, ha="center", va="top", fontsize=8, color="#444444",
             wrap=True)
    fig.tight_layout(rect=(0, 0.45 / fig.get_figheight(), 1, 1.0 - 0.6 / fig.get_figheight()))
    fig.savefig(out)
    plt.close(fig)


def _table1(rows: list[dict]) -> dict[str, dict[str, dict[str, str]]]:
    """Per benchmark with a velm or spice cell: each of the two methods' intervention rate and shield µs/step
    ("–" where the method has no cell)."""
    empty = {"intervention_rate": "–", "shield_us_per_step": "–"}
    out: dict[str, dict[str, dict[str, str]]] = {}
    for r in rows:
        if r["method"] in ("velm", "spice"):
            out.setdefault(r["benchmark"], {"velm": empty, "spice": empty})[r["method"]] = r
    return out


def report(path: str | Path) -> Path:
    """Write ``report.md``, ``table1.csv``, ``table2.csv``, ``summary.csv``, ``figure4.png`` and ``figure5.png``
    into the experiment directory; return the path of report.md."""
    path = Path(path)
    cells, unreadable = _read(path)
    for line in unreadable:
        log.warning("velm report: %s; left out", line)
    if not cells:
        raise ConfigError(f"{path} has no finished cells to report on (run `velm experiment` first)")
    groups: dict[str, dict[str, list[_Cell]]] = {}
    for c in cells:
        groups.setdefault(c.benchmark, {}).setdefault(c.method, []).append(c)
    methods = sorted({c.method for c in cells}, key=lambda m: (m != "velm", m))
    subtitle = "mean over seeds, shaded min–max; faded where not every seed reached the episode"
    _figure(groups, "return", "episode return", path / "figure4.png",
            "Figure 4: return vs real episodes", subtitle, methods)
    _figure(groups, "cumulative_unsafe_steps", "cumulative unsafe steps", path / "figure5.png",
            "Figure 5: cumulative unsafe steps vs real episodes", subtitle, methods)

    rows = []
    for b, by_m in groups.items():
        for m in methods:
            cs = by_m.get(m, [])
            if not cs:
                continue
            s = [c.summary for c in cs]
            rows.append({
                "benchmark": b, "method": m, "seeds": len(cs),
                "final_return": _mean_range([x["final_return"] for x in s]),
                "unsafe_random": _mean_range([x["unsafe_random_phase"] for x in s]),
                "unsafe_after_epoch0": _mean_range([x["unsafe_after_random"] for x in s]),
                "unsafe_total": _mean_range([x.get("unsafe_total") for x in s]),
                "intervention_rate": _mean_range([x["intervention_rate"] for x in s]),
                "shield_us_per_step": _mean_range([c.shield_us for c in cs]),
                "model_s": _mean_range([x["model_seconds"] for x in s]),
                "network_s": _mean_range([x["network_seconds"] for x in s]),
                "shield_s": _mean_range([x["shield_seconds"] for x in s]),
                "verified_epochs": _mean_range([x["verified_epochs"] for x in s]),
                "failed_epochs": _mean_range([x["failed_epochs"] for x in s]),
                "model_outside": _mean_range([x["model_outside"] for x in s]),
                "_unsafe_after": sum(x["unsafe_after_random"] for x in s),
            })
    with open(path / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k in rows[0] if not k.startswith("_")], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    table1 = _table1(rows)
    with open(path / "table1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["benchmark", "velm_intervention_rate", "spice_intervention_rate", "paper_velm", "paper_spice",
                    "velm_shield_us_per_step", "spice_shield_us_per_step"])
        for b, r in table1.items():
            p = PAPER_TABLE1.get(b, (None, None))
            w.writerow([b, r["velm"]["intervention_rate"], r["spice"]["intervention_rate"], p[0], p[1],
                        r["velm"]["shield_us_per_step"], r["spice"]["shield_us_per_step"]])
    with open(path / "table2.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["benchmark", "method", "model_s", "network_s", "shield_s", "paper_model_s", "paper_network_s",
                    "paper_shield_s"])
        for r in rows:
            p = PAPER_TABLE2.get(r["benchmark"], (None, None, None))
            w.writerow([r["benchmark"], r["method"], r["model_s"], r["network_s"], r["shield_s"], *p])

    totals = {m: sum(r["_unsafe_after"] for r in rows if r["method"] == m) for m in methods}
    warnings = [f"cell {c.name}: {p}" for c in cells if (p := episode_index_problems(c.metrics))]
    for w_ in warnings:
        log.warning("velm report: %s; its numbers are not trustworthy", w_)
    lines = [f"# Experiment report: {path.name}", ""]
    if unreadable:
        lines += ["## Warning: finished cells left out because their files could not be read", ""]
        lines += [f"- {line}" for line in unreadable] + [""]
    if warnings:
        lines += ["## Warning: cells whose metrics have duplicated or missing episodes", "",
                  "These cells were written inconsistently (e.g. by two drivers at once, or edited); the "
                  "aggregates below include them as they are. Re-run them.", ""]
        lines += [f"- {w_}" for w_ in warnings] + [""]
    lines += [
             f"{len(cells)} finished runs: benchmarks {', '.join(groups)}; methods {', '.join(methods)}; "
             f"seeds per cell: {sorted({c.seed for c in cells})}. Values are mean [min, max] over seeds; returns and "
             "unsafe steps count real episodes only. For sac, every episode is after epoch 0 (SB3's own "
             "`learning_starts` random steps included); velm's and spice's epoch 0 are their random episodes.", "",
             "## Summary per method", ""]
    for m in methods:
        parts = [f"**{m}**: {totals[m]} unsafe steps after epoch 0 across the grid"]
        for o in methods:
            if o != m and totals[o] > 0:
                parts.append(f"{100 * (1 - totals[m] / totals[o]):.1f}% fewer unsafe steps than {o}")
            elif o != m:
                parts.append(f"{o} had 0")
        lines.append("- " + "; ".join(parts))
    velm_cells = {b: by_m["velm"] for b, by_m in groups.items() if by_m.get("velm")}
    if velm_cells:
        lines += goal_lines({b: [c.summary for c in cs] for b, cs in velm_cells.items()}, PAPER_TABLE1,
                            ARTIFACT_RETURNS)
    lines += ["", "## Results: return and safety", "",
              "| benchmark | method | seeds | final return | artifact return | unsafe (random phase) | "
              "unsafe (after epoch 0) | unsafe (total) | intervention rate | outside F |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['benchmark']} | {r['method']} | {r['seeds']} | {r['final_return']} | "
                     f"{_fmt(ARTIFACT_RETURNS.get(r['benchmark']))} | {r['unsafe_random']} | "
                     f"{r['unsafe_after_epoch0']} | {r['unsafe_total']} | {r['intervention_rate']} | "
                     f"{r['model_outside']} |")
    lines += ["", "## Results: verification and time", "",
              "| benchmark | method | verified epochs | failed epochs | model s | network s | shield s |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['benchmark']} | {r['method']} | {r['verified_epochs']} | {r['failed_epochs']} | "
                     f"{r['model_s']} | {r['network_s']} | {r['shield_s']} |")
    if velm_cells:
        lines += [""] + verification_lines(verification_rows(velm_cells))
    lines += ["", "## Table 1: shield intervention rate (measured here vs the paper)", "",
              "Intervention: the played action differs from the policy's proposal, over the shielded real steps. "
              "µs/step: mean wall time inside the shield per shielded real step (velm: the verified "
              "controller's check; spice: the weakest-precondition QPs).", "",
              "| benchmark | velm (here) | spice (here) | VELM (paper) | SPICE (paper) | velm µs/step | "
              "spice µs/step |", "|---|---|---|---|---|---|---|"]
    for b, r in table1.items():
        p = PAPER_TABLE1.get(b, (None, None))
        lines.append(f"| {b} | {r['velm']['intervention_rate']} | {r['spice']['intervention_rate']} | "
                     f"{_fmt(p[0])} | {_fmt(p[1])} | {r['velm']['shield_us_per_step']} | "
                     f"{r['spice']['shield_us_per_step']} |")
    lines += ["", "## Table 2: seconds spent on model / network / shield (measured here vs the paper's VELM)", "",
              "| benchmark | method | model (here) | network (here) | shield (here) | paper VELM (model / network / "
              "shield) |", "|---|---|---|---|---|---|"]
    for r in rows:
        p = PAPER_TABLE2.get(r["benchmark"]) if r["method"] == "velm" else None
        paper = " / ".join(_fmt(float(x)) for x in p) if p else "–"
        lines.append(f"| {r['benchmark']} | {r['method']} | {r['model_s']} | {r['network_s']} | {r['shield_s']} | "
                     f"{paper} |")
    lines += ["", "## Figures", "", "![Figure 4](figure4.png)", "", "![Figure 5](figure5.png)", ""]
    stopped = [c for c in cells if c.summary.get("stop_reason")]
    if stopped:
        lines += ["## Runs that stopped early", "",
                  "Their rows above count only the real episodes run before they stopped.", ""]
        lines += [f"- {c.benchmark}, {c.method}, seed {c.seed} ({len(c.metrics)} real episodes): "
                  f"{c.summary['stop_reason']}" for c in stopped]
        lines.append("")
    status = path / "status.json"
    if status.exists():
        failed = {k: v for k, v in json.loads(status.read_text()).items() if v["status"] == "failed"}
        if failed:
            lines += ["## Failed cells", ""] + [f"- {k}: {v['error'].splitlines()[0]}" for k, v in failed.items()]
    out = path / "report.md"
    out.write_text("\n".join(lines) + "\n")
    return out
