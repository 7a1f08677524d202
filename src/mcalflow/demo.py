"""`mcalflow demo`: a few hundred exponential galaxies through metacal, no files.

Simulates a ring of noiseless and a paired +g/-g set of noisy exponential galaxies
with GalSim (:func:`mcalflow.testing.exponential_batch`), measures them with
:func:`mcalflow.measure_batch`, and prints the mean response and the recovered shear.
A quick check that an installation works.
"""

from __future__ import annotations

import argparse
import time


def run_demo(n: int = 200, shear: float = 0.02, noise: float = 0.02, seed: int = 1) -> None:
    """Print R and the recovered shear for noiseless and noisy exponential galaxies."""
    # here, not at the top: building the `mcalflow` parser imports this module (for every
    # sub-command: the measurement and sums' modules are ~1.3 s of imports), and the
    # scenes import GalSim
    from mcalflow.config import MetacalConfig
    from mcalflow.measurement import measure_batch
    from mcalflow.stats.sums import ShearSums
    from mcalflow.testing.stamps import exponential_batch

    n = 4 * max(1, n // 4)
    print(f"mcalflow demo: {n} exponential galaxies, true shear g1 = {shear}")
    print(f"{'sample':<26}{'R11':>8}{'R22':>8}{'g1':>11}{'g2':>11}{'m':>11}{'s/obj':>8}")
    noiseless = MetacalConfig(fixnoise=False)
    noisy = MetacalConfig(fixnoise=True, seed=seed)
    for label, sh, sigma, cfg in (
        ("noiseless ring", (shear, 0.0), 0.0, noiseless),
        ("noisy, +g", (shear, 0.0), noise, noisy),
        ("noisy, -g", (-shear, 0.0), noise, noisy),
    ):
        batch = exponential_batch(n, sh, sigma, seed)
        t0 = time.perf_counter()
        table = measure_batch(batch, cfg)
        dt = (time.perf_counter() - t0) / n
        est = ShearSums.from_table(table, cuts="flags == 0", step=cfg.step).estimate().iloc[0]
        m = est["g1"] / sh[0] - 1
        print(f"{label:<26}{est['R11']:8.4f}{est['R22']:8.4f}{est['g1']:11.6f}"
              f"{est['g2']:11.6f}{m:11.2e}{dt:8.3f}")


def register(sub) -> None:
    """Add the ``demo`` sub-command."""
    p = sub.add_parser("demo", help="metacal a few hundred simulated galaxies and print R, g")
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--shear", type=float, default=0.02)
    p.add_argument("--noise", type=float, default=0.02, help="pixel noise sigma")
    p.add_argument("--seed", type=int, default=1)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    run_demo(n=args.n, shear=args.shear, noise=args.noise, seed=args.seed)
    return 0
