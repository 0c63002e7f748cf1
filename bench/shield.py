"""Shield measurements: distil + verify + shield real episodes (velm.bench.shield). Prints a markdown table.

    OMP_NUM_THREADS=1 python bench/shield.py --benchmarks pendulum,cartpole --episodes 100
"""

from __future__ import annotations

import argparse
import logging
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from velm.bench.shield import bench_shield, format_table  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmarks", default="", help="comma-separated names (default: all ten)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    names = [n for n in args.benchmarks.split(",") if n] or None
    rows = bench_shield(names, episodes=args.episodes, seed=args.seed)
    print(format_table(rows))
    for r in rows:
        if not r["verified"]:
            print(f"\n{r['benchmark']}: {r.get('reason', '')}")


if __name__ == "__main__":
    main()
