"""Reachability measurements: python bench/reach.py [--names pendulum acc ...] [--orders 3 4 5].

Prints, per benchmark and Taylor-model order, ms per unbatched call, ms per controller in a batch of 21,
and enclosure / Monte-Carlo hull width ratios at 25/50/100 % of the horizon (true dynamics, LQR controller).
Run with OMP_NUM_THREADS=1 on an otherwise idle machine; timings are medians of --repeats runs.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from velm.bench.reach import bench_rows, format_table  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--names", nargs="*", default=None, help="benchmarks (default: all ten)")
    ap.add_argument("--orders", nargs="*", type=int, default=[3, 4, 5])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=10_000, help="Monte-Carlo initial points")
    ap.add_argument("--eps", type=float, default=0.0, help="model error (0: the true dynamics only)")
    ap.add_argument("--plain", action="store_true", help="plain text instead of Markdown")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    rows = bench_rows(args.names, args.orders, repeats=args.repeats, mc_points=args.points, eps=args.eps)
    print(format_table(rows, markdown=not args.plain))
    print(f"\n1-minute load average before/after: {load0:.1f} / {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
