"""`mcalflow demo`: a few hundred exponential galaxies through metacal, no files.

Simulates a ring of noiseless and a paired +g/-g set of noisy exponential galaxies
with GalSim, measures them with :func:`mcalflow.measure_batch`, and prints the mean
response and the recovered shear. A quick check that an installation works.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mcalflow.batch import measure_batch
from mcalflow.config import MetacalConfig
from mcalflow.stamps import StampBatch
from mcalflow.stats.sums import ShearSums

PIXEL_SCALE = 0.263
STAMP = 48


def simulate_exponentials(
    n: int, shear: tuple[float, float], noise: float, seed: int, ring: bool = True
) -> StampBatch:
    """Exponential galaxies (hlr 0.4-0.8") under a Moffat PSF, optionally noisy.

    Parameters
    ----------
    n : int
        Number of galaxies (a multiple of 4 for the ring).
    shear : (g1, g2)
        Applied reduced shear.
    noise : float
        Gaussian pixel noise sigma (0 for noiseless).
    seed : int
        Seeds shapes, offsets and noise per object index.
    ring : bool
        Rotate consecutive groups of 4 by 0/45/90/135 degrees to cancel intrinsic shape.

    Returns
    -------
    StampBatch
    """
    import galsim  # here, so that every `mcalflow` command does not pay its import

    psf = galsim.Moffat(beta=3.5, fwhm=0.9).shear(g1=0.0, g2=0.025)
    psf_img = psf.drawImage(nx=25, ny=25, scale=PIXEL_SCALE).array
    images = np.empty((n, STAMP, STAMP))
    row0 = np.empty(n)
    col0 = np.empty(n)
    for i in range(n):
        base = i // 4 if ring else i
        rng = np.random.default_rng([seed, base])
        hlr = rng.uniform(0.4, 0.8)
        e = 0.2 * rng.random()
        angle = rng.uniform(0, np.pi) + (np.pi / 4) * (i % 4 if ring else 0)
        dx, dy = rng.uniform(-0.5, 0.5, size=2)
        gal = galsim.Exponential(half_light_radius=hlr, flux=1e3)
        gal = gal.shear(g=e, beta=angle * galsim.radians).shear(g1=shear[0], g2=shear[1])
        img = galsim.Convolve(gal, psf).drawImage(nx=STAMP, ny=STAMP, scale=PIXEL_SCALE,
                                                  offset=(dx, dy)).array
        if noise > 0:
            img = img + np.random.default_rng([seed, base, 1]).normal(0, noise, img.shape)
        images[i] = img
        row0[i] = (STAMP - 1) / 2 + dy
        col0[i] = (STAMP - 1) / 2 + dx
    weight = np.full(images.shape, 1.0 / noise**2 if noise > 0 else 1e4)
    return StampBatch.from_arrays(images, weight, psf_img, row0=row0, col0=col0,
                                  ids=np.arange(n) + (seed << 20))


def run_demo(n: int = 200, shear: float = 0.02, noise: float = 0.02, seed: int = 1) -> None:
    """Print R and the recovered shear for noiseless and noisy exponential galaxies."""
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
        batch = simulate_exponentials(n, sh, sigma, seed)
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
