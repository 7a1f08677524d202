"""Render and measure rates of the simulations, side by side, per core (48x48 stamps).

For each case, in one process: renders ``n`` objects with ``render_range`` (parameters,
drawing, noise, masks: what ``mcalflow sim`` writes and ``mcalflow validate`` streams;
BDK with the k-space renderer of :mod:`mcalflow.sims.kdraw`, rows marked [GalSim] with
GalSim's drawImage, the reference it is tested against), then measures the same stamps
with ``measure_batch`` (metacal + the default estimator, kernels warm). Rates are stamps
per second on one core; the last column is render time / measure time per stamp (1 or
less: rendering costs no more than measuring).
Design cases render every member of each galaxy (members that differ only in the noise
sign share the noiseless image); the streamed case reads the members of one range one
after another from ``SimulatedStamps``, as the tasks of ``mcalflow validate`` do.

    python benchmarks/bench_sims.py [--n 400] [--profile] [--breakdown]

``--profile`` prints the cProfile of BDK-with-knots rendering (top functions by own
time); ``--breakdown`` times the steps of one BDK object drawn by GalSim (parameters,
noise, each GalSim component with its FFT size, masks).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mcalflow.config import MetacalConfig
from mcalflow.measurement import measure_batch
from mcalflow.sims.config import SimConfig
from mcalflow.sims.render import render_range
from mcalflow.sims.runner import member_batch
from mcalflow.stamps import StampBatch


def render(cfg: SimConfig, n: int) -> tuple[float, list[StampBatch]]:
    """Stamps per second rendering ``n`` objects of every member (after a warm-up), and
    the rendered batches."""
    # loads the KDE / catalogs, caches the PSF image and the k-space lattices of the
    # box sizes a run meets (objects outside the timed range)
    render_range(cfg, 10**6, 10**6 + 50)
    t0 = time.perf_counter()
    _, out = render_range(cfg, 5, 5 + n)
    seconds = time.perf_counter() - t0
    ids = np.arange(5, 5 + n)
    return n * len(cfg.members) / seconds, [member_batch(cfg, a, ids) for a in out.values()]


def render_streamed(cfg: SimConfig, n: int, batch_size: int = 100) -> float:
    """Stamps per second reading ``n`` objects of every member from ``SimulatedStamps``,
    range by range (the order of :func:`mcalflow.pipeline.graph.design_tasks`)."""
    from mcalflow.sims.stream import clear_model_cache, design_sources

    sources = design_sources(cfg)
    sources[0].read_batch(0, 5)
    clear_model_cache()
    t0 = time.perf_counter()
    for start in range(5, 5 + n, batch_size):
        for src in sources:
            src.read_batch(start, min(5 + n, start + batch_size))
    return n * len(sources) / (time.perf_counter() - t0)


def measure(batches: list[StampBatch], config: MetacalConfig) -> float:
    """Stamps per second measuring ``batches`` (kernels warmed on two objects first)."""
    measure_batch(batches[0].subset(slice(0, 2)), config)
    t0 = time.perf_counter()
    for batch in batches:
        measure_batch(batch, config)
    return sum(len(b) for b in batches) / (time.perf_counter() - t0)


def profile(n: int, top: int = 25) -> None:
    """cProfile of BDK-with-knots rendering, top functions by own time."""
    import cProfile
    import pstats

    cfg = SimConfig(kind="bdk", n=n + 5, knots=True)
    render_range(cfg, 0, 5)
    prof = cProfile.Profile()
    prof.enable()
    render_range(cfg, 5, 5 + n)
    prof.disable()
    print(f"\ncProfile: render_range of {n} BDK objects with knots (one member)")
    pstats.Stats(prof).sort_stats("tottime").print_stats(top)


def breakdown(n: int) -> None:
    """Mean time of each step of rendering a BDK object with knots, and FFT sizes."""
    import galsim

    from mcalflow.sims import masks
    from mcalflow.sims.galaxies import build_bdk_components
    from mcalflow.sims.render import (
        GSPARAMS,
        _psf_profile,
        draw_noise,
        draw_object,
        member_offset,
        psf_image,
    )

    cfg = SimConfig(kind="bdk", n=n + 5, knots=True)
    render_range(cfg, 0, 5)
    member = cfg.members[0]
    steps: dict[str, list[float]] = {}
    sizes: dict[str, list[int]] = {"smooth": [], "knots": []}

    def timed(label, func, *args, **kw):
        t0 = time.perf_counter()
        out = func(*args, **kw)
        steps.setdefault(label, []).append(time.perf_counter() - t0)
        return out

    for index in range(5, 5 + n):
        obj = timed("draw parameters, offset, mask", draw_object, cfg, index)
        psf = timed("PSF profile", _psf_profile, obj)
        timed("PSF image (cached)", psf_image, cfg, obj)
        noise, _ = timed("noise + fixnoise fields", draw_noise, cfg, index)
        parts = timed("build BDK components", build_bdk_components, obj.params)
        image = galsim.ImageD(cfg.box_size, cfg.box_size, scale=cfg.scale)
        g1, g2 = obj.shear
        for label, gal in zip(("smooth", "knots"), parts, strict=False):
            if len(parts) == 1 and obj.params.is_star:
                label = "star"
            conv = galsim.Convolve([gal.shear(g1=g1, g2=g2), psf], gsparams=GSPARAMS)
            if label in sizes:
                kimage, _ = conv.drawFFT_makeKImage(image)
                sizes[label].append(kimage.array.shape[0])
            timed(f"draw {label} (Convolve + drawImage)", conv.drawImage, image,
                  offset=member_offset(obj, member), add_to_image=True)
        timed("noise + mask", masks.apply_mask, image.array + noise,
              np.ones_like(noise), obj.mask)
    total = sum(sum(v) for v in steps.values())
    print(f"\nbreakdown of {n} BDK objects with knots (one member): "
          f"{1e3 * total / n:.2f} ms/object")
    print(f"{'step':<40} {'ms/object':>10} {'share':>7} {'calls':>6}")
    for label, values in sorted(steps.items(), key=lambda kv: -sum(kv[1])):
        print(f"{label:<40} {1e3 * sum(values) / n:10.3f} {sum(values) / total:7.1%} "
              f"{len(values):6d}")
    for label, values in sizes.items():
        if values:
            v = np.array(values)
            print(f"k-image side ({label}): median {int(np.median(v))}, max {v.max()}, "
                  f"sizes {dict(zip(*np.unique(v, return_counts=True), strict=True))}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=400)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--breakdown", action="store_true")
    args = parser.parse_args()
    n = args.n
    config = MetacalConfig()
    design = dict(paired=True, negate_noise=True)
    galsim = dict(renderer="galsim")
    cases = [
        ("bdk, knots", SimConfig(kind="bdk", n=n + 5, knots=True), n),
        ("bdk, knots [GalSim]", SimConfig(kind="bdk", n=n + 5, knots=True, **galsim), n),
        ("bdk, no knots", SimConfig(kind="bdk", n=n + 5, knots=False), n),
        ("bdk, knots, 10% stars", SimConfig(kind="bdk", n=n + 5, stars=0.1), n),
        ("bdk, knots, +/-g +/-noise", SimConfig(kind="bdk", n=n // 4 + 5, **design), n // 4),
        ("bdk, knots, +/-g +/-noise [GalSim]",
         SimConfig(kind="bdk", n=n // 4 + 5, **design, **galsim), n // 4),
        ("rg", SimConfig(kind="rg", n=n // 4 + 5, shear=None), n // 4),
    ]
    print(f"one core; measure: engine {config.engine}, estimator {config.estimator}, "
          f"kernel {config.kernel}, fixnoise {config.fixnoise}")
    print(f"{'case':<36} {'render/s':>10} {'measure/s':>10} {'render:measure':>15}")
    for label, cfg, count in cases:
        r, batches = render(cfg, count)
        m = measure(batches, config)
        print(f"{label:<36} {r:10.1f} {m:10.1f} {m / r:15.2f}", flush=True)
    cfg = SimConfig(kind="bdk", n=n // 4 + 5, **design)
    print(f"{'bdk, streamed +/-g +/-noise':<36} {render_streamed(cfg, n // 4):10.1f}")
    if args.breakdown:
        breakdown(min(n, 200))
    if args.profile:
        profile(min(n, 200))


if __name__ == "__main__":
    main()
