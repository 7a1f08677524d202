"""Small GalSim scenes for the core tests (rings of galaxies, stars, pure noise)."""

from __future__ import annotations

import galsim
import numpy as np

from mcalflow.metacal.wcs import galsim_wcs
from mcalflow.stamps import StampBatch, pixel_jacobian

SCALE = 0.263
PSF = galsim.Moffat(beta=3.5, fwhm=0.9).shear(g1=0.0, g2=0.025)
DIAGONAL = pixel_jacobian(SCALE)


def rotated_jacobian(scale=SCALE, angle_deg=30.0, wcs_shear=0.02) -> np.ndarray:
    """A pixel scale rotated by ``angle_deg`` with a WCS shear, in MEDS order."""
    th = np.deg2rad(angle_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    shear = np.array([[1 + wcs_shear, 0.0], [0.0, 1 - wcs_shear]]) / np.sqrt(1 - wcs_shear**2)
    uv_of_xy = scale * rot @ shear  # (u, v) from (x, y) = (col, row)
    return uv_of_xy[:, ::-1]  # columns reordered to (row, col)


def ring_batch(
    shear: tuple[float, float],
    jacobian: np.ndarray = DIAGONAL,
    stamp: int = 48,
    profiles=("exp", "dev"),
    hlrs=(0.3, 0.5, 0.8),
    e_int: float = 0.2,
    seed: int = 3,
    psf: galsim.GSObject = PSF,
) -> StampBatch:
    """Noiseless galaxies, each in a ring of 4 orientations (45-degree steps)."""
    wcs = galsim_wcs(jacobian)
    psf_img = psf.drawImage(nx=25, ny=25, wcs=wcs).array
    rng = np.random.default_rng(seed)
    images, row0, col0 = [], [], []
    for prof in profiles:
        for hlr in hlrs:
            beta0 = rng.uniform(0, np.pi)
            dx, dy = rng.uniform(-0.5, 0.5, size=2)
            for k in range(4):
                if prof == "exp":
                    gal = galsim.Exponential(half_light_radius=hlr, flux=100.0)
                else:
                    gal = galsim.DeVaucouleurs(half_light_radius=hlr, flux=100.0)
                beta = (beta0 + k * np.pi / 4) * galsim.radians
                gal = gal.shear(g=e_int, beta=beta).shear(g1=shear[0], g2=shear[1])
                img = galsim.Convolve(gal, psf).drawImage(nx=stamp, ny=stamp, wcs=wcs,
                                                          offset=(dx, dy)).array
                images.append(img)
                row0.append((stamp - 1) / 2 + dy)
                col0.append((stamp - 1) / 2 + dx)
    images = np.array(images)
    return StampBatch.from_arrays(images, np.full(images.shape, 1e6), psf_img,
                                  jacobian=jacobian, row0=row0, col0=col0)


def star_batch(n: int, noise: float, seed: int = 5, flux: float = 100.0) -> StampBatch:
    """Noisy images of the PSF itself at random sub-pixel offsets."""
    psf_img = PSF.drawImage(nx=25, ny=25, scale=SCALE).array
    rng = np.random.default_rng(seed)
    images, row0, col0 = [], [], []
    for _ in range(n):
        dx, dy = rng.uniform(-0.5, 0.5, size=2)
        img = PSF.withFlux(flux).drawImage(nx=48, ny=48, scale=SCALE, offset=(dx, dy)).array
        images.append(img + rng.normal(0, noise, img.shape))
        row0.append(23.5 + dy)
        col0.append(23.5 + dx)
    images = np.array(images)
    return StampBatch.from_arrays(images, np.full(images.shape, 1 / noise**2), psf_img,
                                  row0=row0, col0=col0, ids=np.arange(n) + 1000)


def noise_batch(n: int, sigma: float, seed: int = 7, noise=None) -> StampBatch:
    """Pure Gaussian noise stamps (no object)."""
    rng = np.random.default_rng(seed)
    images = rng.normal(0, sigma, (n, 48, 48))
    psf_img = PSF.drawImage(nx=25, ny=25, scale=SCALE).array
    return StampBatch.from_arrays(images, np.full(images.shape, 1 / sigma**2), psf_img,
                                  noise=noise)


def shear_and_response(results: dict, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean response matrix and calibrated shear ``R^-1 <e>`` from per-type results."""
    e = np.array([np.mean(results["noshear"]["e1"]), np.mean(results["noshear"]["e2"])])
    R = np.empty((2, 2))
    for j, (p, m) in enumerate((("1p", "1m"), ("2p", "2m"))):
        for i, comp in enumerate(("e1", "e2")):
            R[i, j] = np.mean(results[p][comp] - results[m][comp]) / (2 * step)
    return R, np.linalg.solve(R, e)
