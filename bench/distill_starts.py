"""Distillation with trained policies: which start verifies, imitation loss, seconds, intervention rate.

Each argument is a velm run directory (``velm train`` output: ``models/model_*.json`` and
``checkpoint/sac.zip``); the latest model and the checkpointed SAC agent are distilled with the run's
distillation settings (``config.json``), then shielded for a few real episodes. Prints a markdown table.

    OMP_NUM_THREADS=1 python bench/distill_starts.py RUN_DIR [RUN_DIR ...] --episodes 5
    OMP_NUM_THREADS=1 python bench/distill_starts.py RUN_DIR --set distill.switch_times=[]   # time switch off
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def load_run(run: Path, overrides: dict):
    """(card, model, agent, distill config) of a run directory."""
    import velm.benchmarks as vb
    from stable_baselines3 import SAC

    from velm.model import SymbolicModel
    from velm.train.config import TrainConfig, apply_overrides

    cfg_d = json.loads((run / "config.json").read_text())["config"]
    cfg = apply_overrides(TrainConfig.from_dict(cfg_d), overrides) if overrides else TrainConfig.from_dict(cfg_d)
    card = vb.card(cfg.benchmark)
    models = sorted((run / "models").glob("model_*.json"), key=lambda p: int(p.stem.split("_")[1]))
    model = SymbolicModel.from_json(models[-1].read_text())
    agent = SAC.load(run / "checkpoint" / "sac.zip", device="cpu")
    return card, model, agent, cfg.distill


def measure(run: Path, episodes: int, seed: int, overrides: dict) -> dict:
    from dataclasses import replace

    from velm.bench.shield import shielded_episodes
    from velm.control.distill import approximate_card
    from velm.shield.shield import Shield

    card, model, agent, dcfg = load_run(run, overrides)
    t0 = time.perf_counter()
    res = approximate_card(card, model, agent, config=replace(dcfg, seed=seed))
    row = {"benchmark": card.name, "verified": bool(res.verified), "start": res.start,
           "seconds": time.perf_counter() - t0, "reach_calls": res.reach_calls,
           "imitation": getattr(res, "imitation_loss", np.nan), "intervention_rate": np.nan, "unsafe_steps": -1}
    if res.verified and episodes > 0:
        clip = None
        if card.state_clip_low is not None:
            clip = (np.asarray(card.state_clip_low, float), np.asarray(card.state_clip_high, float))
        shield = Shield(model, res, agent, state_clip=clip)
        ep = shielded_episodes(card, shield, episodes, seed=seed + 1000)
        row.update(intervention_rate=shield.stats.intervention_rate, unsafe_steps=ep["unsafe_steps"],
                   mean_return=ep["mean_return"])
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--episodes", type=int, default=5, help="real shielded episodes (0: no replay)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="configuration override of the run's settings, e.g. distill.max_iters=5")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    overrides = dict(s.split("=", 1) for s in args.set)
    print("| benchmark | verified | start | imitation loss | distil+verify s | reach calls | intervention rate "
          "| unsafe steps | mean return |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run in args.runs:
        r = measure(run, args.episodes, args.seed, overrides)
        print(f"| {r['benchmark']} | {r['verified']} | {r['start'][:60]} | {r['imitation']:.3g} | "
              f"{r['seconds']:.2f} | {r['reach_calls']} | {r['intervention_rate']:.3f} | {r['unsafe_steps']} | "
              f"{r.get('mean_return', float('nan')):.1f} |", flush=True)


if __name__ == "__main__":
    main()
