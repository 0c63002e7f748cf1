"""Reachability measurements: speed and tightness on the ten benchmarks' true dynamics.

``bench_rows()`` returns one row per (benchmark, order): milliseconds per unbatched call, per controller in
a batch of 21 perturbed controllers, and the enclosure / Monte-Carlo-hull width ratio (largest over the
state dimensions with a non-zero hull) at 25 %, 50 % and 100 % of the horizon. ``format_table`` renders them.
Timings are medians of wall-clock repeats; set OMP_NUM_THREADS=1 and run on an idle machine. ``TARGET_MS`` holds the speed targets of issue 3 (1/20 of the paper artifact's C++ verifier).
"""

from __future__ import annotations

import time
from typing import Iterable, Sequence

import numpy as np

from velm.bench.cases import benchmark_case, sample_initial, simulate
from velm.reach.engine import reach, reach_batch

__all__ = ["bench_rows", "format_table", "TARGET_MS"]

#: ms per controller in a batch of 21: the C++ verifier's time per call on these cases, divided by 20
TARGET_MS = {"pendulum": 45 / 20, "acc": 200 / 20, "obstacle": 250 / 20, "cartpole": 500 / 20, "lalo": 1200 / 20}


def _ratio(boxes: np.ndarray, traj: np.ndarray, t: int) -> float:
    w = boxes[t, :, 1] - boxes[t, :, 0]
    w_mc = traj[t].max(axis=0) - traj[t].min(axis=0)
    keep = w_mc > 1e-12
    if not keep.any():
        return float("nan")
    return float(np.max(w[keep] / w_mc[keep]))


def bench_rows(
    names: Iterable[str] | None = None,
    orders: Sequence[int] = (3, 4, 5),
    *,
    batch: int = 21,
    repeats: int = 3,
    mc_points: int = 10_000,
    eps: float = 0.0,
    seed: int = 0,
) -> list[dict]:
    """Measure every (benchmark, order); see the module docstring for the columns."""
    from velm.benchmarks import names as all_names

    rows = []
    for name in list(names) if names is not None else list(all_names()):
        case = benchmark_case(name, eps=eps)
        H = case.horizon
        rng = np.random.default_rng(seed)
        traj = simulate(case.model, case.controller, sample_initial(case.init_box, mc_points, rng), H,
                        noise="none" if eps == 0 else "bang", state_clip=case.state_clip, rng=rng)
        ctrl = case.controller
        Ks = ctrl.K[None] * (1 + 0.01 * rng.standard_normal((batch, 1) + ctrl.K.shape[1:]))
        Ks[0] = ctrl.K
        bs = np.broadcast_to(ctrl.b, (batch,) + ctrl.b.shape)
        for k in orders:
            opts = dict(spec=case.spec, order=k, state_clip=case.state_clip)
            single = []
            res = reach(case.model, ctrl, case.init_box, H, **opts)  # warm-up (loads the compiled kernels)
            for _ in range(repeats):
                t0 = time.perf_counter()
                res = reach(case.model, ctrl, case.init_box, H, **opts)
                single.append(time.perf_counter() - t0)
            batched = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                bres = reach_batch(case.model, Ks, bs, ctrl.low, ctrl.high, case.init_box, H, **opts)
                batched.append(time.perf_counter() - t0)
            rows.append({
                "benchmark": name, "order": k, "horizon": H, "status": res.status,
                "ms_single": 1e3 * float(np.median(single)),
                "ms_per_controller_batch": 1e3 * float(np.median(batched)) / batch,
                "target_ms": TARGET_MS.get(name, float("nan")),
                "ratio_25": _ratio(res.boxes, traj, max(1, H // 4)),
                "ratio_50": _ratio(res.boxes, traj, max(1, H // 2)),
                "ratio_100": _ratio(res.boxes, traj, H),
                "batch_ok": int(sum(s == "ok" for s in bres.status)),
                "loss": float(res.loss) if res.loss is not None else float("nan"),
            })
    return rows


def format_table(rows: list[dict], markdown: bool = True) -> str:
    """The rows as a Markdown (or plain) table."""
    head = ["benchmark", "k", "H", "status", "ms/call", "ms/ctrl (B=21)", "target", "ratio 25%", "ratio 50%",
            "ratio 100%"]
    lines = []

    def fmt(x: float, spec: str = ".4f") -> str:
        return "n/a" if x != x else format(x, spec)

    for r in rows:
        tgt = r.get("target_ms", float("nan"))
        line = [r["benchmark"], str(r["order"]), str(r["horizon"]), r["status"], f"{r['ms_single']:.1f}",
                f"{r['ms_per_controller_batch']:.2f}",
                "-" if tgt != tgt else f"{tgt:.2f} ({'met' if r['ms_per_controller_batch'] <= tgt else 'MISSED'})",
                fmt(r["ratio_25"]), fmt(r["ratio_50"]), fmt(r["ratio_100"])]
        lines.append(line)
    if markdown:
        out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        out += ["| " + " | ".join(line) + " |" for line in lines]
        return "\n".join(out)
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(head)]
    out = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    out += ["  ".join(c.ljust(w) for c, w in zip(line, widths)) for line in lines]
    return "\n".join(out)
