"""Metacal engine benchmark: the Fourier engine against the FFT floor, GalSim and peers.

Every row runs ``measure_batch`` (5 types, fixnoise, ``am``) on noisy exponential
galaxies (S/N ~ 20-50). Two geometries:

- **axis-aligned** (the original rows): 48x48 stamps, a plain 0.263"/pixel Jacobian, a
  Moffat PSF shared by every object (and a "varying PSF" row where each object has its
  own), the fixnoise field drawn from ``(seed, id)``; GalSim reference engine beside it.
- **realistic**: 51x51 stamps, WCS Jacobians rotated (0, 30, 60 degrees) and sheared
  (a few per cent) with a small per-object jitter (``--jac-jitter``: the local Jacobian of
  a TAN projection changes across a tile, so no two objects share bitwise geometry and
  nothing geometry-dependent is reused), a PSF image per object drawn by GalSim
  (Kolmogorov, or Kolmogorov x an aberrated, obscured ``OpticalPSF``) at a sub-pixel
  offset, and the fixnoise field taken from a noise image of the input (as MEDS
  ``noise_cutouts``).

**FFT floor.** The time of the FFTs the Fourier engine cannot avoid, on its own grids for
that geometry (:func:`fft_floor`): forward transforms of image, noise and PSF on the
padded grid (``_even_fast_len(PAD_FACTOR * max(stamp, psf))``: 96 for 48x48, 108 for
51x51), one inverse per type on the output grid (``good_fft_size(stamp + OUT_MARGIN)``,
64), single precision as the engine does them. Rows print ``x floor`` = (time per
object) / (floor per object), for the whole ``measure_batch`` and for the engine alone.
**FFT pairs per object** is (time per object) / (time of one forward + inverse FFT of a
stamp-sized image, ``rfft2`` + ``irfft2`` of 51x51 float64): a machine-independent unit
to compare codes that use different grids.

**Peers** (``--peer ngmix``, ``--peer anacal``; repeatable) are timed on the same
realistic stamps in the same rounds, interleaved with the Fourier engine:

- *ngmix* (github esheldon/ngmix): per object ``Observation`` (image, weight, noise image,
  ``ngmix.Jacobian`` from the same WCS, PSF observation), ``get_all_metacal(psf=
  "fitgauss", fixnoise=True, use_noise_image=True)`` for the 5 types and ``run_admom``
  on each (the same job as ``measure_batch`` with ``am``). Median R11 of both codes is
  printed as a check that they do the same work.
- *AnaCal* (PyPI ``anacal``; FPFS shapelet moments with analytic responses: a different
  estimator): batched as its docs recommend, one ``anacal.fpfs.process_image`` call on
  a mosaic of the stamps (64x64 cells, the stamp at the centre, the margin filled with
  noise of the same variance; built outside the timing) with one shared PSF image, the
  noise images as its ``noise_array``, the detection catalogue at the object centres
  (detection itself is not timed, as mcalflow is given its stamps). AnaCal takes a pixel
  scale, not a Jacobian: the WCS rotation and shear are ignored (its timing does not
  depend on them).

Peers are measured, never imported by mcalflow: when one cannot be imported the bench
says so and skips it.

Peer environment (outside the repository; the bench runs in the project's venv and
appends the peer venv's site-packages to ``sys.path`` *after* its own, so both codes use
the project's numpy, numba and GalSim)::

    python3 -m venv /tmp/peers/venv
    /tmp/peers/venv/bin/pip install numpy==2.4.6 numba==0.68.1 scipy==1.17.1 \\
        galsim==2.8.5 anacal                        # same versions as .venv (pip list)
    # ngmix is not on the package index: fetch its source (the search tool's fetch of
    # github:esheldon/ngmix gives a git directory), export a tree and install it
    git --git-dir=/work/.mirror/esheldon+ngmix/repo archive HEAD | tar -x -C /tmp/peers/ngmix-src
    /tmp/peers/venv/bin/pip install --no-deps /tmp/peers/ngmix-src
    export MCALFLOW_PEER_SITE=/tmp/peers/venv/lib/python3.11/site-packages

Runs (CPU time of one core; the box may be shared, so rounds alternate the codes and
the best round of each is kept, with the per-round ratios beside it)::

    python benchmarks/bench_engine.py --n-galsim 40 --n 500 --rounds 5
    python benchmarks/bench_engine.py --skip-axis --peer ngmix --peer anacal --rounds 5
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: per-core numbers

import galsim  # noqa: E402
import numpy as np  # noqa: E402
import scipy.fft as sfft  # noqa: E402

from mcalflow.config import MetacalConfig  # noqa: E402
from mcalflow.measurement import build_table, measure_batch, measure_types  # noqa: E402
from mcalflow.metacal import engine_fourier as ef  # noqa: E402
from mcalflow.metacal import get_metacal, make_kernels, psf_moments  # noqa: E402
from mcalflow.metacal.fixnoise import fixnoise_fields  # noqa: E402
from mcalflow.metacal.kernels import Kernels  # noqa: E402
from mcalflow.metacal.missing import replace_masked  # noqa: E402
from mcalflow.metacal.wcs import galsim_wcs  # noqa: E402
from mcalflow.registry import KERNELS  # noqa: E402
from mcalflow.stamps import StampBatch, pixel_jacobian  # noqa: E402

SCALE = 0.263
PSF = galsim.Moffat(beta=3.5, fwhm=0.9).shear(g1=0.0, g2=0.025)
SIGMA = 0.1
#: realistic rows: label, WCS rotation (degrees), WCS shear (g1, g2), PSF kind
REAL_GEOMETRIES = (
    ("rot  0, g_wcs (+.02, .00), Kolmogorov", 0.0, (0.02, 0.0), "kolmogorov"),
    ("rot 30, g_wcs (+.01, .02), optical", 30.0, (0.01, 0.02), "optical"),
    ("rot 60, g_wcs (-.03, .01), Kolmogorov", 60.0, (-0.03, 0.01), "kolmogorov"),
)
REAL_STAMP = 51
REAL_PSF = 25
#: AnaCal's FFT cell (FpfsConfig.npix) and shapelet scale (arcsec)
ANACAL_NPIX = 64
ANACAL_SIGMA = 0.52
#: starting T (arcsec^2) of ngmix's adaptive moments: about a galaxy convolved with the
#: reconvolution kernel (admom iterates from there)
NGMIX_T_GUESS = 0.8


# ------------------------------------------------------------------------------ stamps
def make_batch(n: int, stamp: int = 48, sigma: float = SIGMA, seed: int = 1,
               vary_psf: bool = False) -> StampBatch:
    """Noisy exponential galaxies (S/N ~ 20-50), Moffat PSF, plain pixel-scale WCS.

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


def wcs_jacobian(scale: float, angle_deg: float, g1: float, g2: float) -> np.ndarray:
    """MEDS-order Jacobian of a pixel scale rotated by ``angle_deg`` and sheared by (g1, g2).

    ``(u, v) = scale R(angle) S(g) (x, y)`` with x the column, S GalSim's unit-determinant
    shear matrix; returned as ``[[dudrow, dudcol], [dvdrow, dvdcol]]``.
    """
    th = np.deg2rad(angle_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    shear = np.array([[1 + g1, g2], [g2, 1 - g1]]) / np.sqrt(1 - g1 * g1 - g2 * g2)
    return (scale * rot @ shear)[:, ::-1].copy()


def _psf_pool(kind: str, rng: np.random.Generator, size: int = 12) -> list[galsim.GSObject]:
    """PSF profiles to draw from: Kolmogorov, or Kolmogorov x an aberrated OpticalPSF."""
    pool = []
    for _ in range(size):
        atm = galsim.Kolmogorov(fwhm=rng.uniform(0.75, 0.95)).shear(
            g1=rng.uniform(-0.03, 0.03), g2=rng.uniform(-0.03, 0.03))
        if kind == "optical":
            # aberrations (waves) of a good wide-field camera; much larger ones give PSFs
            # whose transform dips below the fitgauss kernel (an ill-posed deconvolution)
            opt = galsim.OpticalPSF(lam_over_diam=0.2, obscuration=0.3,
                                    defocus=rng.uniform(-0.15, 0.15),
                                    astig1=rng.uniform(-0.1, 0.1),
                                    astig2=rng.uniform(-0.1, 0.1),
                                    coma1=rng.uniform(-0.05, 0.05),
                                    coma2=rng.uniform(-0.05, 0.05))
            atm = galsim.Convolve(atm, opt)
        pool.append(atm)
    return pool


def make_real_batch(n: int, angle_deg: float, wcs_shear: tuple[float, float], psf_kind: str,
                    stamp: int = REAL_STAMP, psf_size: int = REAL_PSF, sigma: float = SIGMA,
                    jitter: float = 3e-4, seed: int = 2) -> StampBatch:
    """Realistic stamps: rotated + sheared WCS (jittered per object), a PSF image per
    object at a sub-pixel offset, and a noise image (the fixnoise field) per object.

    Parameters
    ----------
    n : int
    angle_deg : float
        WCS rotation.
    wcs_shear : (float, float)
        WCS shear (g1, g2).
    psf_kind : {"kolmogorov", "optical"}
    stamp, psf_size : int
        Stamp and PSF image sizes (pixels).
    sigma : float
        Noise sigma per pixel.
    jitter : float
        RMS of the per-object relative perturbation of the Jacobian (0: all share one).
    seed : int

    Returns
    -------
    StampBatch
    """
    rng = np.random.default_rng(seed)
    base = wcs_jacobian(SCALE, angle_deg, *wcs_shear)
    pool = _psf_pool(psf_kind, rng)
    images, noises, psfs, jacs, cen, pcen = [], [], [], [], [], []
    for _ in range(n):
        jac = base @ (np.eye(2) + jitter * rng.normal(size=(2, 2)))
        wcs = galsim_wcs(jac)
        psf = pool[rng.integers(len(pool))]
        pdx, pdy = rng.uniform(-0.5, 0.5, size=2)
        psfs.append(psf.drawImage(nx=psf_size, ny=psf_size, wcs=wcs, offset=(pdx, pdy)).array)
        gal = galsim.Exponential(half_light_radius=rng.uniform(0.3, 0.7),
                                 flux=rng.uniform(25, 60))
        gal = gal.shear(g1=rng.uniform(-0.2, 0.2), g2=rng.uniform(-0.2, 0.2))
        dx, dy = rng.uniform(-0.5, 0.5, size=2)
        img = galsim.Convolve(gal, psf).drawImage(nx=stamp, ny=stamp, wcs=wcs,
                                                  offset=(dx, dy)).array
        images.append(img + rng.normal(0, sigma, img.shape))
        noises.append(rng.normal(0, sigma, img.shape))
        jacs.append(jac)
        cen.append(((stamp - 1) / 2 + dy, (stamp - 1) / 2 + dx))
        pcen.append(((psf_size - 1) / 2 + pdy, (psf_size - 1) / 2 + pdx))
    images = np.array(images)
    cen, pcen = np.array(cen), np.array(pcen)
    return StampBatch.from_arrays(images, np.full(images.shape, sigma**-2), np.array(psfs),
                                  jacobian=np.array(jacs), row0=cen[:, 0], col0=cen[:, 1],
                                  psf_row0=pcen[:, 0], psf_col0=pcen[:, 1],
                                  ids=np.arange(n), noise=np.array(noises))


# ------------------------------------------------------------------------------ timing
def timed(fn: Callable, *args, repeat: int = 1) -> tuple[float, Any]:
    """Best CPU time of ``repeat`` calls (CPU, not wall: the box may be shared)."""
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn(*args)
        best = min(best, time.process_time() - t0)
    return best, out


def fft_floor(n: int, stamp: int, psf_size: int, ntypes: int,
              dtype: type = np.float32) -> float:
    """Seconds for the minimum FFTs of the Fourier engine on ``n`` objects.

    Forward ``rfft2`` of image, noise and PSF on the engine's padded grid, one inverse
    ``irfft2`` per type on its output grid; single precision, as the engine's
    transforms are.
    """
    npad = ef._even_fast_len(int(np.ceil(ef.PAD_FACTOR * max(stamp, psf_size))))
    nout = ef.good_fft_size(stamp + ef.OUT_MARGIN)
    fwd = np.random.default_rng(0).normal(size=(n, npad, npad)).astype(dtype)
    inv = sfft.rfft2(np.random.default_rng(1).normal(size=(n * ntypes, nout, nout)).astype(dtype))
    t_fwd, _ = timed(lambda: sfft.rfft2(fwd, workers=1), repeat=3)
    t_inv, _ = timed(lambda: sfft.irfft2(inv, s=(nout, nout), workers=1), repeat=3)
    return 3 * t_fwd + t_inv  # image, noise, PSF forward; one inverse per type


def fft_pair(n: int, stamp: int) -> float:
    """Seconds per stamp of one ``rfft2`` + ``irfft2`` of a ``stamp x stamp`` float64 image."""
    arr = np.random.default_rng(2).normal(size=(n, stamp, stamp))
    t, _ = timed(lambda: sfft.irfft2(sfft.rfft2(arr, workers=1), s=(stamp, stamp), workers=1),
                 repeat=3)
    return t / n


# ------------------------------------------------------------------------------- steps
#: engine functions timed inside metacal_fourier (looked up at call time)
ENGINE_STAGES = {
    "_forward": "forward FFTs (+ deapodise)",
    "_ring_maxk": "PSF maxk (ring DFTs)",
    "_kernel_spectrum": "kernel spectrum",
    "metacal_spectra": "k-space kernel (gathers)",
    "_unique_stamps": "PSF dedup",
    "_rotated_psf_half": "rotated PSF (fixnoise)",
}


class _ClockedFFT:
    """Stand-in for ``scipy.fft`` inside the engine: times the inverse transforms."""

    def __init__(self, spent: dict[str, float]) -> None:
        self._spent = spent

    def __getattr__(self, name: str) -> Any:
        fn = getattr(sfft, name)
        if name not in ("ifft", "irfft"):
            return fn

        def clocked(*a, **k):
            t0 = time.process_time()
            out = fn(*a, **k)
            self._spent["inverse FFTs"] += time.process_time() - t0
            return out

        return clocked


def _clocked(fn: Callable, spent: dict[str, float], key: str) -> Callable:
    """``fn`` adding its CPU time to ``spent[key]``."""
    def clocked(*args, **kwargs):
        t0 = time.process_time()
        out = fn(*args, **kwargs)
        spent[key] += time.process_time() - t0
        return out
    return clocked


def engine_stages(image: np.ndarray, batch: StampBatch, kern: Kernels, cfg: MetacalConfig,
                  noise: np.ndarray | None, repeat: int = 3) -> dict[str, float]:
    """Seconds of each stage of one ``metacal_fourier`` call (best of ``repeat``).

    The stages are the engine's module functions (:data:`ENGINE_STAGES`) and its inverse
    FFTs, wrapped with clocks; ``other`` is the rest (set-up arithmetic, phases, copies).
    """
    best: dict[str, float] = {}
    originals = {name: getattr(ef, name) for name in ENGINE_STAGES}
    for _ in range(repeat):
        spent = dict.fromkeys(list(ENGINE_STAGES.values()) + ["inverse FFTs"], 0.0)
        for name, fn in originals.items():
            setattr(ef, name, _clocked(fn, spent, ENGINE_STAGES[name]))
        ef.sfft = _ClockedFFT(spent)
        try:
            t0 = time.process_time()
            ef.metacal_fourier(batch.with_arrays(image=image), kern, cfg, noise)
            total = time.process_time() - t0
        finally:
            for name, fn in originals.items():
                setattr(ef, name, fn)
            ef.sfft = sfft
        spent["other"] = total - sum(spent.values())
        spent["engine total"] = total
        for key, sec in spent.items():
            best[key] = min(best.get(key, np.inf), sec)
    return best


def steps(batch: StampBatch, cfg: MetacalConfig,
          repeat: int = 5) -> tuple[dict[str, float], dict[str, float]]:
    """Seconds of each step of measure_batch (same calls as get_metacal/build_table),
    best of ``repeat``, and the engine's own stages."""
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
    t, noise = timed(fixnoise_fields, batch.weight, batch.ids, cfg.seed, batch.noise, repeat=3)
    out["noise field"] = t
    filled = batch.with_arrays(image=image)
    t, _ = timed(lambda: ef.metacal_fourier(filled, kern, cfg, noise), repeat=repeat)
    out["engine"] = t  # best of 3 (the first call of a process pays the page faults of its
    # output stack: ~0.2 ms/object on a VM)
    stages = engine_stages(image, batch, kern, cfg, noise, repeat=repeat)
    mcal = get_metacal(batch, cfg)
    t, _ = timed(measure_types, batch, mcal, cfg, repeat=repeat)
    out["am (5 types)"] = t
    t_all, _ = timed(build_table, batch, mcal, cfg, repeat=repeat)
    out["table (+am)"] = max(t_all - out["am (5 types)"], 0.0)  # best-of difference
    return out, stages


def print_steps(label: str, b: StampBatch, cfg: MetacalConfig, floor: float) -> None:
    """The per-step table of measure_batch, with the engine split into its stages."""
    parts, stages = steps(b, cfg)
    total = sum(parts.values())
    n = len(b)
    print(f"\n# fourier measure_batch by step ({n} objects, {label}); "
          f"FFT floor {1e3 * floor:.3f} ms/object")
    print(f"{'step':30s} {'ms/object':>10s} {'share':>7s} {'x floor':>8s}")
    for name, sec in parts.items():
        print(f"{name:30s} {1e3 * sec / n:10.3f} {100 * sec / total:6.1f}% "
              f"{sec / n / floor:8.2f}")
        if name == "engine":
            for stage, s in stages.items():
                if stage == "engine total":
                    continue
                print(f"{'  ' + stage:30s} {1e3 * s / n:10.3f} {100 * s / total:6.1f}% "
                      f"{s / n / floor:8.2f}")
    print(f"{'total':30s} {1e3 * total / n:10.3f} {100.0:6.1f}% {total / n / floor:8.2f}")


# ------------------------------------------------------------------------------- peers
def load_peer(name: str, site: str | None) -> ModuleType | None:
    """Import a peer (``ngmix`` or ``anacal``), appending ``site`` to ``sys.path``."""
    if site and site not in sys.path:
        sys.path.append(site)  # after the project's own packages
    try:
        return importlib.import_module(name)
    except Exception as exc:  # noqa: BLE001 - any import failure means "skip"
        print(f"# peer {name}: not importable ({type(exc).__name__}: {exc}); skipped. "
              f"See the module docstring for the peer venv (--peer-site / "
              f"MCALFLOW_PEER_SITE).")
        return None


def ngmix_metacal_am(ngmix: ModuleType, batch: StampBatch, types: tuple[str, ...],
                     step: float, seed: int = 3) -> dict[str, np.ndarray]:
    """ngmix's metacal (fitgauss, fixnoise from the noise images) + admom on each type.

    Returns ``{type: e1 array}`` (NaN where metacal or admom failed).
    """
    rng = np.random.RandomState(seed)
    n = len(batch)
    out = {t: np.full(n, np.nan) for t in types}
    for i in range(n):
        (dudrow, dudcol), (dvdrow, dvdcol) = batch.jacobian[i]
        jac = ngmix.Jacobian(row=batch.row0[i], col=batch.col0[i], dudrow=dudrow,
                             dudcol=dudcol, dvdrow=dvdrow, dvdcol=dvdcol)
        pjac = ngmix.Jacobian(row=batch.psf_row0[i], col=batch.psf_col0[i], dudrow=dudrow,
                              dudcol=dudcol, dvdrow=dvdrow, dvdcol=dvdcol)
        psf_obs = ngmix.Observation(batch.psf[i], weight=np.full(batch.psf[i].shape, 1e6),
                                    jacobian=pjac)
        obs = ngmix.Observation(batch.image[i], weight=batch.weight[i], jacobian=jac,
                                psf=psf_obs, noise=batch.noise[i])
        try:
            mcal = ngmix.metacal.get_all_metacal(obs, psf="fitgauss", step=step,
                                                 fixnoise=True, use_noise_image=True,
                                                 rng=rng, types=list(types))
        except Exception:  # noqa: BLE001 - a failed object is a NaN row, as in mcalflow
            continue
        for t in types:
            res = ngmix.admom.run_admom(mcal[t], guess=NGMIX_T_GUESS, rng=rng)
            if res["flags"] == 0:
                out[t][i] = res["e"][0]
    return out


def anacal_inputs(anacal: ModuleType, batch: StampBatch) -> dict:
    """Arguments of one ``anacal.fpfs.process_image`` call on a mosaic of the stamps.

    Each stamp sits at the centre of an ``ANACAL_NPIX`` cell whose margin is noise of the
    same variance (the noise images likewise, for ``noise_array``); the detection
    catalogue holds the object centres; one PSF image (the first object's, centred on
    the cell's pixel ``npix // 2`` as AnaCal wants) is shared. Built outside the timing.
    """
    n, ny, nx = batch.image.shape
    cell = ANACAL_NPIX
    side = int(np.ceil(np.sqrt(n)))
    rng = np.random.default_rng(4)
    sigma = float(np.median(1 / np.sqrt(batch.weight[:, 0, 0])))
    gal = rng.normal(0, sigma, (side * cell, side * cell))
    noise = rng.normal(0, sigma, gal.shape)
    oy, ox = (cell - ny) // 2, (cell - nx) // 2
    det = np.zeros(n, dtype=[("y", "f8"), ("x", "f8")])
    for i in range(n):
        r, c = divmod(i, side)
        gal[r * cell + oy: r * cell + oy + ny, c * cell + ox: c * cell + ox + nx] = batch.image[i]
        noise[r * cell + oy: r * cell + oy + ny, c * cell + ox: c * cell + ox + nx] = batch.noise[i]
        det["y"][i] = r * cell + oy + batch.row0[i]
        det["x"][i] = c * cell + ox + batch.col0[i]
    py, px = batch.psf.shape[1:]
    psf = np.zeros((cell, cell))
    psf[cell // 2 - py // 2: cell // 2 - py // 2 + py,
        cell // 2 - px // 2: cell // 2 - px // 2 + px] = batch.psf[0]
    return dict(fpfs_config=anacal.fpfs.FpfsConfig(npix=cell, sigma_shapelets1=ANACAL_SIGMA),
                pixel_scale=SCALE, noise_variance=sigma**2,
                mag_zero=anacal._anacal.task.THRESHOLD_REF_MAG_ZERO, gal_array=gal,
                psf_array=psf, noise_array=noise, detection=det)


def anacal_measure(anacal: ModuleType, inputs: dict) -> np.ndarray:
    """AnaCal FPFS on the mosaic: one ``process_image`` call for the whole batch."""
    return anacal.fpfs.process_image(**inputs)


def median_r11(e1: dict[str, np.ndarray], step: float) -> float:
    """Median per-object R11 from ``{type: e1}``."""
    return float(np.nanmedian((e1["1p"] - e1["1m"]) / (2 * step)))


# -------------------------------------------------------------------------------- main
def axis_aligned(args: argparse.Namespace) -> None:
    """The original rows: 48x48, plain pixel scale, constant and varying Moffat PSF."""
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
    floors = []
    for _ in range(args.rounds):
        for name, (b, cfg) in cases.items():
            per_round[name].append(timed(measure_batch, b, cfg)[0] / len(b))
        floors.append(fft_floor(args.n, 48, 25, len(cfg_f.types)) / args.n)
    per = {name: min(times) for name, times in per_round.items()}
    floor = min(floors)
    floors = np.array(floors)
    pair = fft_pair(args.n, 48)
    per["FFT floor"] = floor
    print(f"# axis-aligned: kernel={args.kernel}, 48x48 stamps, 5 types + fixnoise + am, "
          f"1 core, best of {args.rounds} interleaved rounds; FFT pair (48x48) "
          f"{1e3 * pair:.4f} ms")
    print(f"{'':24s} {'ms/object':>10s} {'objects/s':>10s} {'vs galsim':>10s} "
          f"{'per-round ratio':>17s} {'x floor':>8s} {'per round':>11s} {'FFT pairs':>10s}")
    ref = per["galsim measure_batch"]
    g_rounds = np.array(per_round["galsim measure_batch"])
    for name, sec in per.items():
        spread = fspread = ""
        if name in per_round and name != "galsim measure_batch":
            r = g_rounds / np.array(per_round[name])
            spread = f"{r.min():7.1f}-{r.max():.1f}x"
            f = np.array(per_round[name]) / floors
            fspread = f"{f.min():5.2f}-{f.max():.2f}"
        print(f"{name:24s} {1e3 * sec:10.3f} {1 / sec:10.1f} {ref / sec:9.1f}x {spread:>17s} "
              f"{sec / floor:8.2f} {fspread:>11s} {sec / pair:10.1f}")
    print(f"fourier / FFT floor: {per['fourier measure_batch'] / floor:.1f}x "
          f"(varying PSF {per['  same, varying PSF'] / floor:.1f}x)")
    if args.steps:
        for label, b in (("constant PSF", cases["fourier measure_batch"][0]),
                         ("varying PSF", vbatch)):
            print_steps(f"axis-aligned, {label}", b, cfg_f, floor)
    sys.stdout.flush()


def realistic(args: argparse.Namespace) -> None:
    """Rotated + sheared WCS rows against the FFT floor, the per-step split, the peers."""
    cfg = MetacalConfig(kernel=args.kernel, engine="fourier")
    batches = {label: make_real_batch(args.n_real, angle, g, kind, jitter=args.jac_jitter)
               for label, angle, g, kind in REAL_GEOMETRIES}
    first = next(iter(batches.values()))
    measure_batch(first.subset(slice(0, 4)), cfg)  # numba compile / cache load
    pair = fft_pair(args.n_real, REAL_STAMP)
    peers = {name: load_peer(name, args.peer_site) for name in args.peer}
    peers = {k: v for k, v in peers.items() if v is not None}
    peer_label = REAL_GEOMETRIES[args.peer_geometry][0]
    peer_batch = batches[peer_label]
    ng_batch = peer_batch.subset(slice(0, args.n_peer))
    if "ngmix" in peers:
        ngmix_metacal_am(peers["ngmix"], ng_batch.subset(slice(0, 2)), cfg.types, cfg.step)
    if "anacal" in peers:
        an_inputs = anacal_inputs(peers["anacal"], peer_batch)
        anacal_measure(peers["anacal"], anacal_inputs(peers["anacal"], peer_batch.subset(
            slice(0, 4))))

    per_round: dict[str, list[float]] = {label: [] for label in batches}
    engine_round: dict[str, list[float]] = {label: [] for label in batches}
    peer_round: dict[str, list[float]] = {name: [] for name in peers}
    cfg_g = MetacalConfig(kernel=args.kernel, engine="galsim")
    gs_batch = peer_batch.subset(slice(0, args.n_galsim_real))
    if args.n_galsim_real:
        measure_batch(gs_batch.subset(slice(0, 1)), cfg_g)
        peer_round["galsim"] = []
    floors = []
    for _ in range(args.rounds):
        floors.append(fft_floor(args.n_real, REAL_STAMP, REAL_PSF, len(cfg.types))
                      / args.n_real)
        for label, b in batches.items():
            per_round[label].append(timed(measure_batch, b, cfg)[0] / len(b))
            mcal_time = _engine_only(b, cfg)
            engine_round[label].append(mcal_time / len(b))
        if "ngmix" in peers:
            t, _ = timed(ngmix_metacal_am, peers["ngmix"], ng_batch, cfg.types, cfg.step)
            peer_round["ngmix"].append(t / len(ng_batch))
        if "anacal" in peers:
            t, _ = timed(anacal_measure, peers["anacal"], an_inputs)
            peer_round["anacal"].append(t / len(peer_batch))
        if args.n_galsim_real:
            t, _ = timed(measure_batch, gs_batch, cfg_g)
            peer_round["galsim"].append(t / len(gs_batch))

    floor = min(floors)
    floors = np.array(floors)
    print(f"\n# realistic geometry: kernel={args.kernel}, {REAL_STAMP}x{REAL_STAMP} stamps, "
          f"{REAL_PSF}x{REAL_PSF} PSF per object, Jacobian jitter {args.jac_jitter:g}, noise "
          f"images, 5 types + fixnoise + am, {args.n_real} objects, best of {args.rounds} "
          f"interleaved rounds")
    print(f"# FFT floor {1e3 * floor:.3f} ms/object; FFT pair ({REAL_STAMP}x{REAL_STAMP}) "
          f"{1e3 * pair:.4f} ms")
    print(f"{'geometry':40s} {'ms/object':>10s} {'objects/s':>10s} {'x floor':>8s} "
          f"{'per-round':>11s} {'engine':>8s} {'eng x fl':>8s} {'FFT pairs':>10s}")
    for label in batches:
        sec = min(per_round[label])
        eng = min(engine_round[label])
        r = np.array(per_round[label]) / floors  # each round against its own floor
        print(f"{label:40s} {1e3 * sec:10.3f} {1 / sec:10.1f} {sec / floor:8.2f} "
              f"{r.min():5.2f}-{r.max():.2f} {1e3 * eng:8.3f} {eng / floor:8.2f} "
              f"{sec / pair:10.1f}")

    if peer_round:
        ours = np.array(per_round[peer_label])
        print(f"\n# peers on the same stamps ({peer_label}); ngmix on the first "
              f"{len(ng_batch)} objects, AnaCal batched over all {len(peer_batch)}, the "
              f"GalSim engine on the first {len(gs_batch)}")
        print(f"{'code':40s} {'ms/object':>10s} {'objects/s':>10s} {'FFT pairs':>10s} "
              f"{'mcalflow speed-up (per round)':>32s}")
        print(f"{'mcalflow fourier measure_batch':40s} {1e3 * ours.min():10.3f} "
              f"{1 / ours.min():10.1f} {ours.min() / pair:10.1f}")
        for name, times in peer_round.items():
            t = np.array(times)
            ratio = t / ours
            version = getattr(peers.get(name), "__version__", "?")
            label = {"ngmix": f"ngmix {version} metacal+admom",
                     "anacal": f"anacal {version} fpfs (batched)",
                     "galsim": "mcalflow galsim engine (reference)"}[name]
            print(f"{label:40s} {1e3 * t.min():10.3f} {1 / t.min():10.1f} "
                  f"{t.min() / pair:10.1f} {t.min() / ours.min():13.2f}x "
                  f"({ratio.min():.2f}-{ratio.max():.2f}, median {np.median(ratio):.2f})")
        if "ngmix" in peers:
            ng = ngmix_metacal_am(peers["ngmix"], ng_batch, cfg.types, cfg.step)
            res = measure_types(ng_batch, get_metacal(ng_batch, cfg), cfg)
            ours_e1 = {t: np.where(res[t]["flags"] == 0, res[t]["e1"], np.nan)
                       for t in cfg.types}
            print(f"# check: median R11 on those {len(ng_batch)} objects: mcalflow "
                  f"{median_r11(ours_e1, cfg.step):.4f}, ngmix "
                  f"{median_r11(ng, cfg.step):.4f} (same method and noise images; the "
                  f"implementations differ)")

    if args.steps:
        print_steps(f"realistic, {peer_label}", peer_batch, cfg, floor)
    sys.stdout.flush()


def _engine_only(b: StampBatch, cfg: MetacalConfig) -> float:
    """CPU seconds of the Fourier engine alone on ``b`` (inputs prepared outside)."""
    psf_mom = psf_moments(b.psf, b.jacobian, b.psf_row0, b.psf_col0)
    kern = make_kernels(cfg.kernel, b.psf, b.jacobian, b.psf_row0, b.psf_col0, cfg.step,
                        psf_mom=psf_mom)
    noise = fixnoise_fields(b.weight, b.ids, cfg.seed, b.noise)
    t, _ = timed(lambda: ef.metacal_fourier(b, kern, cfg, noise))
    return t


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=500, help="objects per round, axis-aligned rows")
    ap.add_argument("--n-galsim", type=int, default=40, help="objects per round, GalSim engine")
    ap.add_argument("--n-real", type=int, default=256, help="objects per realistic row")
    ap.add_argument("--n-galsim-real", type=int, default=0,
                    help="objects per round for the GalSim engine on the peers' row (0: skip)")
    ap.add_argument("--n-peer", type=int, default=20,
                    help="objects per round for ngmix (AnaCal takes the whole row)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (best kept)")
    ap.add_argument("--kernel", default="fitgauss", choices=KERNELS.names)
    ap.add_argument("--jac-jitter", type=float, default=3e-4,
                    help="per-object relative Jacobian jitter of the realistic rows")
    ap.add_argument("--peer", action="append", default=[], choices=("ngmix", "anacal"),
                    help="time a peer code on the realistic stamps (repeatable)")
    ap.add_argument("--peer-site", default=os.environ.get("MCALFLOW_PEER_SITE"),
                    help="site-packages of the peer venv (default $MCALFLOW_PEER_SITE)")
    ap.add_argument("--peer-geometry", type=int, default=1,
                    help="index of the realistic row the peers run on (default the 30 deg row)")
    ap.add_argument("--skip-axis", action="store_true", help="skip the axis-aligned rows")
    ap.add_argument("--skip-real", action="store_true", help="skip the realistic rows")
    ap.add_argument("--no-steps", dest="steps", action="store_false",
                    help="skip the per-step tables")
    args = ap.parse_args(argv)
    if not args.skip_axis:
        axis_aligned(args)
    if not args.skip_real:
        realistic(args)


if __name__ == "__main__":
    main()
