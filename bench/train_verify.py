"""Does the real pipeline verify in its first velm epoch? Quick preset, tiny budgets, one benchmark at a time.

    OMP_NUM_THREADS=1 python bench/train_verify.py --benchmarks pendulum,acc [--distill max_iters=10]
Prints per epoch: verification status, shield (distil+verify) seconds, and the intervention rate.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile

os.environ.setdefault("OMP_NUM_THREADS", "1")

BUDGET = {"real_episodes": 6, "episodes_per_epoch": 2, "max_epochs": 2, "verify_retries": 0,
          "sac.steps_per_epoch": 500, "sac.eval_every": 500}
ALL = "pendulum,acc,obstacle,obstacle_mid,road_2d,car_racing,cartpole,cartpole_move,cartpole_swing,lalo"


def main() -> None:
    from velm.train import train
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmarks", default=ALL)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--distill", default="", help="comma-separated key=value distillation overrides")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    extra = {f"distill.{kv.split('=')[0]}": kv.split("=")[1] for kv in args.distill.split(",") if kv}
    for name in args.benchmarks.split(","):
        with tempfile.TemporaryDirectory() as out:
            res = train(name, "quick", seed=args.seed, out=out, plots=False, **BUDGET, **extra)
        for e in res.epochs:
            if str(e.get("verification", "")).startswith("n/a"):
                continue
            print(f"{name:15s} epoch {e.get('epoch', '?')}: {str(e.get('verification')):36s} "
                  f"shield {float(e.get('shield_seconds') or 0):6.2f} s  {e.get('note', '')[:90]}", flush=True)
        print(f"{name:15s} summary: verified epochs {res.summary.get('verified_epochs')}, "
              f"intervention rate {res.summary.get('intervention_rate')}", flush=True)


if __name__ == "__main__":
    main()
