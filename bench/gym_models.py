"""Model learning on gymnasium's Pendulum-v1 and MountainCarContinuous-v0 (velm.bench.gym_models): held-out and
test NRMSE in and out of distribution, eps, delta_M, share of test transitions inside F, seconds, size.

    OMP_NUM_THREADS=1 python bench/gym_models.py                          # both envs; sparse, operon, operon-medium
    OMP_NUM_THREADS=1 python bench/gym_models.py --variants sparse -v      # quick, with the learned expressions
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

from velm.bench.gym_models import CASES, VARIANTS, format_expressions, format_rows, gym_model_rows  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=",".join(CASES), help="comma-separated gymnasium ids (default: both)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, from {','.join(VARIANTS)}")
    p.add_argument("--fit-episodes", type=int, default=10)
    p.add_argument("--test-episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1,
                   help="learn each variant this many times (learn seeds seed, seed+1, ...)")
    p.add_argument("--eps-floor", type=float, help="relative floor on eps (default: LearnConfig's)")
    p.add_argument("--width", type=int, default=200, help="characters shown of each expression with -v")
    p.add_argument("--json", help="also write the rows (without the models) to this file")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress and print the learned expressions")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    envs = [e for e in args.envs.split(",") if e]
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(envs) - set(CASES)) + sorted(set(variants) - set(VARIANTS))
    if unknown:
        p.error(f"unknown env(s) or variant(s) {unknown}; envs: {sorted(CASES)}, variants: {sorted(VARIANTS)}")
    rows = gym_model_rows(envs, variants, args.fit_episodes, args.test_episodes, args.seed,
                          args.eps_floor, args.repeats)
    print(format_rows(rows))
    if args.verbose:
        print()
        print(format_expressions(rows, args.width))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([{k: v for k, v in r.items() if k != "model"} for r in rows], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
