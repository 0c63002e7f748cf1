"""Model-learning measurements (``velm bench model``, bench/model.py): rows per benchmark and backend."""

from __future__ import annotations

import logging
import time
from typing import Any, Iterable, Sequence

import numpy as np
import sympy

from velm.model.config import LearnConfig
from velm.model.learn import learn
from velm.model.metrics import open_loop_error

__all__ = ["bench_rows", "format_rows", "expression_size"]

log = logging.getLogger(__name__)


def expression_size(model) -> int:
    """Total number of nodes of the next-state expression trees (state symbols and constants included)."""
    return int(sum(len(list(sympy.preorder_traversal(e))) for e in model.exprs))


def _episode(tr, k: int) -> tuple[np.ndarray, np.ndarray]:
    idx = np.flatnonzero(tr.episode == k)
    idx = idx[np.argsort(tr.t[idx])]
    states = np.vstack([tr.states[idx], tr.next_states[idx[-1:]]])
    return states, tr.actions[idx]


def bench_rows(
    names: Iterable[str] | None = None,
    backends: Sequence[str] = ("sparse", "operon"),
    episodes: int = 4,
    seed: int = 0,
    config: LearnConfig | None = None,
    open_loop_steps: int = 50,
) -> list[dict[str, Any]]:
    """Learn a model per benchmark and backend from ``episodes`` random episodes and measure it.

    Each row: ``benchmark``, ``backend``, ``n`` (transitions), ``seconds`` (fit, including the bound),
    ``nrmse`` (held-out, per dimension) and ``nrmse_max``, ``eps`` (per dimension), ``delta_M``,
    ``confidence``, ``size`` (expression nodes), ``open_loop`` (per dimension: max over the first
    ``open_loop_steps`` steps of |model rollout - real| on a fresh random episode, model without noise)
    and ``open_loop_rel`` (the max over dimensions of that error divided by the state's std on the episode).
    """
    from velm.benchmarks import card, collect, make
    from velm.benchmarks import names as all_names

    rows = []
    for name in names if names is not None else all_names():
        c = card(name)
        data = collect(make(name), episodes, seed=seed)
        fresh = collect(make(name), 1, seed=seed + 1000)
        states, actions = _episode(fresh, 0)
        for backend in backends:
            t0 = time.perf_counter()
            m = learn(data, c, backend=backend, seed=seed, config=config)
            seconds = time.perf_counter() - t0
            ol = open_loop_error(m, states, actions, open_loop_steps)
            std = states[: open_loop_steps + 1].std(axis=0)
            rel = float(np.max(ol / np.where(std > 0, std, 1.0)))
            rows.append({
                "benchmark": name, "backend": backend, "n": len(data), "seconds": seconds,
                "nrmse": list(m.meta["nrmse_holdout"]), "nrmse_max": float(max(m.meta["nrmse_holdout"])),
                "eps": [float(x) for x in m.eps], "delta_M": float(m.delta), "confidence": float(m.confidence),
                "size": expression_size(m), "open_loop": [float(x) for x in ol], "open_loop_rel": rel,
                "model": m,
            })
            log.info("%s/%s: %.2fs, nrmse max %.2g", name, backend, seconds, rows[-1]["nrmse_max"])
    return rows


def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{v:.1e}" for v in values)


def format_rows(rows: Sequence[dict[str, Any]], markdown: bool = True) -> str:
    """The rows as a Markdown (or plain) table."""
    head = ["benchmark", "backend", "N", "fit s", "held-out NRMSE per dim", "eps per dim", "delta_M", "size",
            "open-loop 50 (rel)"]
    lines = []
    body = [
        [r["benchmark"], r["backend"], str(r["n"]), f"{r['seconds']:.2f}", _fmt(r["nrmse"]), _fmt(r["eps"]),
         f"{r['delta_M']:.3f}", str(r["size"]), f"{r['open_loop_rel']:.1e}"]
        for r in rows
    ]
    if markdown:
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        lines += ["| " + " | ".join(b) + " |" for b in body]
    else:
        widths = [max(len(x) for x in col) for col in zip(head, *body)]
        for row in [head, *body]:
            lines.append("  ".join(x.ljust(w) for x, w in zip(row, widths)))
    return "\n".join(lines)
