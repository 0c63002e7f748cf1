"""Certificate checker timing: per benchmark, distil + verify a controller on a learned model (as a training
epoch does), write its certificate, and time ``velm.certificate.check`` on it. Prints a markdown table.

    OMP_NUM_THREADS=1 python bench/certificate.py --benchmarks pendulum,acc --repeats 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import velm.benchmarks as vb  # noqa: E402
from velm.bench.shield import heuristic_policy, learned_model  # noqa: E402
from velm.certificate import check, write  # noqa: E402
from velm.control import DistillConfig, approximate_card  # noqa: E402
from velm.control.lqr import dlqr, linearise  # noqa: E402


def lqr_policy(card, model):
    """A stiff LQR policy holding the origin (for ``obstacle+lqr``: verified in modal coordinates only)."""
    A, B, _ = linearise(model, np.zeros(card.n_state), np.zeros(card.n_action))
    K = dlqr(A, B, np.eye(card.n_state), np.eye(card.n_action))
    return lambda S: np.clip(-np.atleast_2d(S) @ K.T, card.action_low, card.action_high)


def row(name: str, repeats: int, folder: Path) -> dict:
    """``name``: a benchmark, or ``<benchmark>+lqr`` for the LQR policy instead of the heuristic one."""
    base, _, variant = name.partition("+")
    card = vb.card(base)
    model = learned_model(card, seed=0)
    t0 = time.perf_counter()
    policy = lqr_policy(card, model) if variant == "lqr" else heuristic_policy(card, model)
    res = approximate_card(card, model, policy, config=DistillConfig(max_iters=10) if variant else None)
    verify_s = time.perf_counter() - t0
    out = {"benchmark": name, "n": card.n_state, "H": card.horizon, "verified": res.verified}
    if not res.verified:
        return {**out, "note": res.reason[:80]}
    path = write(folder / f"{name.replace('+', '_')}.json", card, model, res, epoch=1)
    times, result = [], None
    for _ in range(repeats):
        result = check(path)
        times.append(result.seconds)
    return {**out, "coordinates": "identity" if res.coords.identity else "modal",
            "clip": card.state_clip_low is not None, "eps_max": float(np.max(model.eps)), "verify_s": verify_s,
            "check_s": statistics.median(times), "boxes": result.boxes, "ok": result.ok,
            "note": "" if result.ok else result.message[:80], "kib": path.stat().st_size / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmarks", default="", help="comma-separated names (default: all ten and obstacle+lqr)")
    ap.add_argument("--repeats", type=int, default=3, help="checks per certificate (the median is reported)")
    args = ap.parse_args()
    names = [n for n in args.benchmarks.split(",") if n] or [*vb.names(), "obstacle+lqr"]
    print("| benchmark | n | H | coordinates | state clip | eps max | verify s | certificate KiB | check s | "
          "boxes | re-proved |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            r = row(name, args.repeats, Path(tmp))
            if not r["verified"]:
                print(f"| {name} | {r['n']} | {r['H']} | not verified: {r['note']} | | | | | | | |", flush=True)
                continue
            print(f"| {name} | {r['n']} | {r['H']} | {r['coordinates']} | {'yes' if r['clip'] else 'no'} | "
                  f"{r['eps_max']:.3g} | {r['verify_s']:.1f} | {r['kib']:.0f} | {r['check_s']:.2f} | {r['boxes']} | "
                  f"{'yes' if r['ok'] else 'NO: ' + r['note']} |", flush=True)


if __name__ == "__main__":
    main()
