"""Speed of the BDK simulation: objects per second per core (48x48 stamps).

Times ``render_range`` (parameters, rendering, noise, masks) in one process, so the
numbers are per core; a ``--workers N`` run scales them by about N.

    python benchmarks/bench_sims.py [--n 400]
"""

from __future__ import annotations

import argparse
import time

from mcalflow.sims.config import SimConfig
from mcalflow.sims.render import render_range


def bench(cfg: SimConfig, n: int) -> float:
    """Objects per second rendering ``n`` objects of ``cfg`` (after a warm-up)."""
    render_range(cfg, 0, 5)  # loads the KDE, caches the PSF image
    t0 = time.perf_counter()
    render_range(cfg, 5, 5 + n)
    return n * len(cfg.members) / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=400)
    args = parser.parse_args()
    cases = [
        ("bdk, knots", SimConfig(kind="bdk", n=args.n + 5, knots=True)),
        ("bdk, no knots", SimConfig(kind="bdk", n=args.n + 5, knots=False)),
        ("bdk, knots, 10% stars", SimConfig(kind="bdk", n=args.n + 5, stars=0.1)),
        ("rg", SimConfig(kind="rg", n=args.n // 4 + 5, shear=None)),
    ]
    print(f"{'case':<24} {'objects/s/core':>15}")
    for label, cfg in cases:
        n = args.n if cfg.kind == "bdk" else args.n // 4
        print(f"{label:<24} {bench(cfg, n):15.1f}")


if __name__ == "__main__":
    main()
