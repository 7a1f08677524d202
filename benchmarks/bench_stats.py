"""Throughput of ShearSums.from_table: rows/s with 3 cuts and 100 patches.

Run: ``python benchmarks/bench_stats.py [--rows 1000000 2000000] [--repeat 3]``.
Prints a table (best of ``repeat``); also times merging and the estimate.
"""

from __future__ import annotations

import argparse
import time

import pyarrow as pa

from mcalflow.stats.sums import ShearSums
from mcalflow.testing import synthetic_catalog

CUTS = ["flags == 0", "s2n > 10 & T_ratio > 0.5 & flags == 0", "s2n > 20 & flags == 0"]
NPATCH = 100


def best_time(fn, repeat: int) -> float:
    """Best wall time of ``repeat`` calls."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rows", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"ShearSums.from_table: {len(CUTS)} cuts, {NPATCH} patches, 5 types")
    print(
        f"{'rows':>10} {'input':>8} {'seconds':>9} {'rows/s':>12} {'merge ms':>9} "
        f"{'estimate ms':>12}"
    )
    for n in args.rows:
        cat = synthetic_catalog(n, seed=0, npatch=NPATCH)
        for kind, table in (("dict", cat), ("arrow", pa.table(cat))):
            sums = ShearSums.from_table(table, CUTS, patch="patch", npatch=NPATCH)
            t = best_time(
                lambda table=table: ShearSums.from_table(table, CUTS, patch="patch", npatch=NPATCH),
                args.repeat,
            )
            t_merge = best_time(lambda sums=sums: sums + sums, args.repeat)
            t_est = best_time(sums.estimate, args.repeat)
            print(
                f"{n:>10d} {kind:>8} {t:>9.3f} {n / t:>12.3e} {1e3 * t_merge:>9.2f} "
                f"{1e3 * t_est:>12.2f}"
            )


if __name__ == "__main__":
    main()
