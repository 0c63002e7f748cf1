"""Model-learning measurements: seconds to fit, held-out NRMSE, eps, delta_M, size, 50-step open-loop error.

    OMP_NUM_THREADS=1 python bench/model.py                      # all ten benchmarks, both backends
    OMP_NUM_THREADS=1 python bench/model.py --backend sparse pendulum cartpole
    OMP_NUM_THREADS=1 python bench/model.py --operon-preset test  # the quick operon settings
"""

from __future__ import annotations

import argparse
import json
import sys

from velm.bench.model import bench_rows, format_rows
from velm.model.config import LearnConfig, OperonConfig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("benchmarks", nargs="*", help="benchmark names (default: all)")
    p.add_argument("--backend", choices=["sparse", "operon", "both"], default="both")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--operon-preset", choices=["default", "medium", "test"], default="default")
    p.add_argument("--json", help="also write the rows (without the models) to this file")
    args = p.parse_args(argv)
    operon = {"default": OperonConfig(), "medium": OperonConfig.medium_preset(), "test": OperonConfig.test_preset()}
    cfg = LearnConfig(operon=operon[args.operon_preset])
    backends = ("sparse", "operon") if args.backend == "both" else (args.backend,)
    rows = bench_rows(args.benchmarks or None, backends, args.episodes, args.seed, cfg)
    print(format_rows(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([{k: v for k, v in r.items() if k != "model"} for r in rows], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
