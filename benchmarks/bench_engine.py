"""Metacal engine benchmark: GalSim reference vs the batched Fourier engine.

Both engines run ``measure_batch`` (5 types, fixnoise, ``am``) on the same 48x48 noisy
stamps; the floor is the time of the FFTs the Fourier engine cannot avoid (forward
transforms of image, noise and PSF on its padded grid, one inverse per type, in single
precision as the engine does them). The benchmark PSF is the same for every object (the
engine then shares its deconvolution stage); the "varying PSF" row gives every object its
own PSF, the general case. Further tables split the Fourier ``measure_batch`` into its
steps, to show what dominates.

    python benchmarks/bench_engine.py --n-galsim 40 --n 500 --rounds 5
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: per-core numbers

import galsim  # noqa: E402
import numpy as np  # noqa: E402
import scipy.fft as sfft  # noqa: E402

from mcalflow.batch import build_table, measure_batch, measure_types  # noqa: E402
from mcalflow.config import MetacalConfig  # noqa: E402
from mcalflow.metacal import engine_fourier as ef  # noqa: E402
from mcalflow.metacal import get_metacal, make_kernels, psf_moments  # noqa: E402
from mcalflow.metacal.fixnoise import noise_fields  # noqa: E402
from mcalflow.metacal.missing import replace_masked  # noqa: E402
from mcalflow.metacal.wcs import galsim_wcs  # noqa: E402
from mcalflow.stamps import StampBatch, pixel_jacobian  # noqa: E402

SCALE = 0.263
PSF = galsim.Moffat(beta=3.5, fwhm=0.9).shear(g1=0.0, g2=0.025)


def make_batch(n: int, stamp: int = 48, sigma: float = 0.1, seed: int = 1,
               vary_psf: bool = False) -> StampBatch:
    """Noisy exponential galaxies (S/N ~ 20-50), Moffat PSF, diagonal WCS.

    The PSF is the same for every object unless ``vary_psf``: then each object has its
    own (FWHM 0.85-0.95", e2 0-0.05), so nothing PSF-dependent can be shared.
    """
    jac = pixel_jacobian(SCALE)
    wcs = galsim_wcs(jac)
    psf_img = PSF.drawImage(nx=25, ny=25, wcs=wcs).array
    rng = np.random.default_rng(seed)
    images, row0, col0 = [], [], []
    psfs = []
    for _ in range(n):
        if vary_psf:
            psf = galsim.Moffat(beta=3.5, fwhm=rng.uniform(0.85, 0.95)).shear(
                g1=0.0, g2=rng.uniform(0.0, 0.05))
            psfs.append(psf.drawImage(nx=25, ny=25, wcs=wcs).array)
        else:
            psf = PSF
        gal = galsim.Exponential(half_light_radius=rng.uniform(0.3, 0.7),
                                 flux=rng.uniform(25, 60))
        gal = gal.shear(g1=rng.uniform(-0.2, 0.2), g2=rng.uniform(-0.2, 0.2))
        dx, dy = rng.uniform(-0.5, 0.5, size=2)
        img = galsim.Convolve(gal, psf).drawImage(nx=stamp, ny=stamp, wcs=wcs,
                                                  offset=(dx, dy)).array
        images.append(img + rng.normal(0, sigma, img.shape))
        row0.append((stamp - 1) / 2 + dy)
        col0.append((stamp - 1) / 2 + dx)
    images = np.array(images)
    return StampBatch.from_arrays(images, np.full(images.shape, sigma**-2),
                                  np.array(psfs) if vary_psf else psf_img,
                                  jacobian=jac, row0=row0, col0=col0, ids=np.arange(n))


def timed(fn, *args, repeat: int = 1):
    """Best CPU time of ``repeat`` calls (CPU, not wall: the box may be shared)."""
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn(*args)
        best = min(best, time.process_time() - t0)
    return best, out


def fft_floor(n: int, stamp: int, psf_size: int, ntypes: int, dtype=np.float32) -> float:
    """Seconds for the minimum FFTs of the Fourier engine on ``n`` objects.

    Single precision by default, as the engine's transforms are.
    """
    npad = ef.good_fft_size(int(np.ceil(ef.PAD_FACTOR * max(stamp, psf_size))))
    nout = ef.good_fft_size(stamp + ef.OUT_MARGIN)
    fwd = np.random.default_rng(0).normal(size=(n, npad, npad)).astype(dtype)
    inv = sfft.rfft2(np.random.default_rng(1).normal(size=(n * ntypes, nout, nout)).astype(dtype))
    t_fwd, _ = timed(lambda: sfft.rfft2(fwd, workers=1), repeat=3)
    t_inv, _ = timed(lambda: sfft.irfft2(inv, s=(nout, nout), workers=1), repeat=3)
    return 3 * t_fwd + t_inv  # image, noise, PSF forward; one inverse per type


def steps(batch: StampBatch, cfg: MetacalConfig) -> dict[str, float]:
    """Seconds of each step of measure_batch (same calls as get_metacal/build_table), best of 3."""
    out = {}
    t, psf_mom = timed(psf_moments, batch.psf, batch.jacobian, batch.psf_row0, batch.psf_col0,
                        repeat=3)
    out["psf moments"] = t
    t, kern = timed(lambda: make_kernels(cfg.kernel, batch.psf, batch.jacobian, batch.psf_row0,
                                         batch.psf_col0, cfg.step, psf_mom=psf_mom), repeat=3)
    out["kernels"] = t
    t, (image, *_rest) = timed(lambda: replace_masked(
        batch.image, batch.weight, batch.bmask, batch.jacobian, batch.row0, batch.col0), repeat=3)
    out["mask fill"] = t
    t, noise = timed(noise_fields, batch.weight, batch.ids, cfg.seed, batch.noise, repeat=3)
    out["noise field"] = t
    t, _ = timed(lambda: ef.metacal_fourier(image, batch.psf, batch.jacobian, batch.row0,
                                            batch.col0, batch.psf_row0, batch.psf_col0, kern,
                                            cfg.types, cfg.step, noise), repeat=3)
    out["engine"] = t  # best of 3 (the first call of a process pays the page faults of its
    # output stack: ~0.2 ms/object on a VM)
    kernel_time = _kernel_share(image, batch, kern, cfg, noise)
    mcal = get_metacal(batch, cfg)
    t, _ = timed(measure_types, batch, mcal, cfg, repeat=3)
    out["am (5 types)"] = t
    t_all, _ = timed(build_table, batch, mcal, cfg, repeat=3)
    out["table (+am)"] = t_all - out["am (5 types)"]
    return out, kernel_time


def _kernel_share(image, batch, kern, cfg, noise) -> float:
    """Seconds spent in the numba k-space kernel (gathers + per-point arithmetic) alone."""
    spent = []
    orig = ef.metacal_spectra

    def clocked(*a):
        t0 = time.process_time()
        orig(*a)
        spent[-1] += time.process_time() - t0

    ef.metacal_spectra = clocked
    try:
        for _ in range(3):
            spent.append(0.0)
            ef.metacal_fourier(image, batch.psf, batch.jacobian, batch.row0, batch.col0,
                               batch.psf_row0, batch.psf_col0, kern, cfg.types, cfg.step, noise)
    finally:
        ef.metacal_spectra = orig
    return min(spent)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=500, help="objects per round, Fourier engine")
    ap.add_argument("--n-galsim", type=int, default=40, help="objects per round, GalSim engine")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (best kept)")
    ap.add_argument("--kernel", default="fitgauss")
    args = ap.parse_args(argv)

    n = max(args.n, args.n_galsim)
    batch = make_batch(n)
    vbatch = make_batch(args.n, vary_psf=True)
    cfg_f = MetacalConfig(kernel=args.kernel, engine="fourier")
    cfg_g = MetacalConfig(kernel=args.kernel, engine="galsim")
    measure_batch(batch.subset(slice(0, 4)), cfg_f)  # numba compile / cache load
    measure_batch(batch.subset(slice(0, 2)), cfg_g)

    # this box is shared: engines alternate within each round and the best round of each
    # is kept; the per-round ratios show how much the machine moved meanwhile
    cases = {"galsim measure_batch": (batch.subset(slice(0, args.n_galsim)), cfg_g),
             "fourier measure_batch": (batch.subset(slice(0, args.n)), cfg_f),
             "  same, varying PSF": (vbatch, cfg_f)}
    per_round = {name: [] for name in cases}
    for _ in range(args.rounds):
        for name, (b, cfg) in cases.items():
            per_round[name].append(timed(measure_batch, b, cfg)[0] / len(b))
    per = {name: min(times) for name, times in per_round.items()}
    per["FFT floor"] = fft_floor(args.n, 48, 25, len(cfg_f.types)) / args.n
    print(f"# kernel={args.kernel}, 48x48 stamps, 5 types + fixnoise + am, 1 core, "
          f"best of {args.rounds} interleaved rounds")
    print(f"{'':24s} {'ms/object':>10s} {'objects/s':>10s} {'vs galsim':>10s} "
          f"{'per-round ratio':>17s}")
    ref = per["galsim measure_batch"]
    g_rounds = np.array(per_round["galsim measure_batch"])
    for name, sec in per.items():
        spread = ""
        if name in per_round and name != "galsim measure_batch":
            r = g_rounds / np.array(per_round[name])
            spread = f"{r.min():7.1f}-{r.max():.1f}x"
        print(f"{name:24s} {1e3 * sec:10.3f} {1 / sec:10.1f} {ref / sec:9.1f}x {spread:>17s}")
    print(f"fourier / FFT floor: {per['fourier measure_batch'] / per['FFT floor']:.1f}x "
          f"(varying PSF {per['  same, varying PSF'] / per['FFT floor']:.1f}x)")

    for label, b in (("constant PSF", cases["fourier measure_batch"][0]), ("varying PSF", vbatch)):
        parts, kernel_time = steps(b, cfg_f)
        total = sum(parts.values())
        print(f"\n# fourier measure_batch by step ({len(b)} objects, {label})")
        print(f"{'step':24s} {'ms/object':>10s} {'share':>7s}")
        for name, sec in parts.items():
            print(f"{name:24s} {1e3 * sec / len(b):10.3f} {100 * sec / total:6.1f}%")
            if name == "engine":
                print(f"{'  of which k-space kernel':24s} {1e3 * kernel_time / len(b):10.3f} "
                      f"{100 * kernel_time / total:6.1f}%")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
