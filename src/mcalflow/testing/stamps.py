"""Fake stamp batches: small GalSim scenes of known content.

Every scene is drawn under the same Moffat PSF (:data:`PSF`) on 0.263"/pixel stamps
unless told otherwise, with each object at a random sub-pixel offset whose centre the
batch records (:func:`draw_stamp`). The scenes are deterministic functions of their
arguments.

GalSim is imported with this module; :mod:`mcalflow.testing` imports it on first use of
one of these names.
"""

from __future__ import annotations

from collections.abc import Sequence

import galsim
import numpy as np

from mcalflow.metacal.wcs import galsim_wcs
from mcalflow.stamps import DEFAULT_PIXEL_SCALE, StampBatch, pixel_jacobian

#: pixel scale of every scene (arcsec / pixel; DECam's)
PIXEL_SCALE = DEFAULT_PIXEL_SCALE
#: the plain pixel-scale Jacobian in MEDS order (u along columns, v along rows)
PIXEL_JACOBIAN = pixel_jacobian(PIXEL_SCALE)
#: side of the image stamps (pixels)
STAMP = 48
#: side of the PSF images (pixels)
PSF_SIZE = 25
#: the PSF of every scene: a slightly elliptical Moffat of FWHM 0.9"
PSF = galsim.Moffat(beta=3.5, fwhm=0.9).shear(g1=0.0, g2=0.025)


def rotated_jacobian(scale: float = PIXEL_SCALE, angle_deg: float = 30.0, g1: float = 0.02,
                     g2: float = 0.0) -> np.ndarray:
    """A pixel scale rotated by ``angle_deg`` and sheared by ``(g1, g2)``, in MEDS order.

    ``(u, v) = scale R(angle) S(g) (x, y)`` with x the column, y the row and S GalSim's
    unit-determinant shear matrix.

    Parameters
    ----------
    scale : float
        Pixel scale (arcsec / pixel).
    angle_deg : float
        Rotation of the pixel grid on the sky (degrees).
    g1, g2 : float
        Shear of the pixel grid (the WCS distortion).

    Returns
    -------
    ndarray (2, 2)
        ``[[dudrow, dudcol], [dvdrow, dvdcol]]``.
    """
    th = np.deg2rad(angle_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    shear = np.array([[1 + g1, g2], [g2, 1 - g1]]) / np.sqrt(1 - g1 * g1 - g2 * g2)
    uv_of_xy = scale * rot @ shear  # (u, v) from (x, y) = (col, row)
    return uv_of_xy[:, ::-1].copy()  # columns reordered to (row, col)


def draw_stamp(
    profile: galsim.GSObject,
    stamp: int,
    offset: tuple[float, float],
    wcs: galsim.BaseWCS | None = None,
    scale: float | None = None,
) -> tuple[np.ndarray, float, float]:
    """``profile`` drawn on a ``stamp x stamp`` image, offset from the stamp's centre.

    Parameters
    ----------
    profile : galsim.GSObject
        What to draw (convolve a galaxy with the PSF first).
    stamp : int
        Side of the image (pixels).
    offset : (dx, dy)
        Offset of the profile's centre from the stamp's true centre (pixels; x is the
        column).
    wcs : galsim.BaseWCS, optional
        The WCS of the image, or
    scale : float, optional
        a plain pixel scale (arcsec / pixel).

    Returns
    -------
    image : ndarray (stamp, stamp)
    row0, col0 : float
        Centre of the profile in zero-based pixels (the StampBatch convention).
    """
    dx, dy = offset
    image = profile.drawImage(nx=stamp, ny=stamp, wcs=wcs, scale=scale, offset=(dx, dy)).array
    return image, (stamp - 1) / 2 + dy, (stamp - 1) / 2 + dx


def exponential_batch(
    n: int, shear: tuple[float, float], noise: float, seed: int, ring: bool = True
) -> StampBatch:
    """Exponential galaxies (hlr 0.4-0.8", flux 1000) under :data:`PSF`, optionally noisy.

    Each object is a function of ``(seed, object index)`` only (of ``(seed, ring
    index)`` with ``ring``), so a batch of ``n`` objects is the first ``n`` of any
    longer one. These are the galaxies of ``mcalflow demo``.

    Parameters
    ----------
    n : int
        Number of galaxies (a multiple of 4 for the ring).
    shear : (g1, g2)
        Applied reduced shear.
    noise : float
        Gaussian pixel noise sigma (0 for noiseless: the weights are then 1e4).
    seed : int
        Seeds shapes, offsets and noise per object index; ids are ``index + seed << 20``.
    ring : bool
        Rotate consecutive groups of 4 by 0/45/90/135 degrees to cancel intrinsic shape.

    Returns
    -------
    StampBatch
        :data:`STAMP`-pixel stamps of :data:`PIXEL_SCALE`, one PSF image for all.
    """
    psf_img = PSF.drawImage(nx=PSF_SIZE, ny=PSF_SIZE, scale=PIXEL_SCALE).array
    images = np.empty((n, STAMP, STAMP))
    row0 = np.empty(n)
    col0 = np.empty(n)
    for i in range(n):
        base = i // 4 if ring else i
        rng = np.random.default_rng([seed, base])
        hlr = rng.uniform(0.4, 0.8)
        e = 0.2 * rng.random()
        angle = rng.uniform(0, np.pi) + (np.pi / 4) * (i % 4 if ring else 0)
        offset = rng.uniform(-0.5, 0.5, size=2)
        gal = galsim.Exponential(half_light_radius=hlr, flux=1e3)
        gal = gal.shear(g=e, beta=angle * galsim.radians).shear(g1=shear[0], g2=shear[1])
        img, row0[i], col0[i] = draw_stamp(galsim.Convolve(gal, PSF), STAMP, offset,
                                           scale=PIXEL_SCALE)
        if noise > 0:
            img = img + np.random.default_rng([seed, base, 1]).normal(0, noise, img.shape)
        images[i] = img
    weight = np.full(images.shape, 1.0 / noise**2 if noise > 0 else 1e4)
    return StampBatch.from_arrays(images, weight, psf_img, row0=row0, col0=col0,
                                  ids=np.arange(n) + (seed << 20))


def ring_batch(
    shear: tuple[float, float],
    jacobian: np.ndarray = PIXEL_JACOBIAN,
    stamp: int = STAMP,
    profiles: Sequence[str] = ("exp", "dev"),
    hlrs: Sequence[float] = (0.3, 0.5, 0.8),
    e_int: float = 0.2,
    seed: int = 3,
    psf: galsim.GSObject = PSF,
) -> StampBatch:
    """Noiseless galaxies, each in a ring of 4 orientations (45-degree steps).

    With no noise and the ring cancelling intrinsic shape, metacal recovers ``shear``
    up to its second-order term (DESIGN.md section 5).

    Parameters
    ----------
    shear : (g1, g2)
        Applied reduced shear.
    jacobian : ndarray (2, 2)
        MEDS-order Jacobian of every stamp (e.g. :func:`rotated_jacobian`).
    stamp : int
        Side of the stamps (odd sizes work too).
    profiles : sequence of {"exp", "dev"}
        Exponential and/or de Vaucouleurs galaxies.
    hlrs : sequence of float
        Half-light radii (arcsec): one ring per profile and radius.
    e_int : float
        Intrinsic ellipticity |g| of every galaxy.
    seed : int
        Seeds the ring angles and the offsets.
    psf : galsim.GSObject
        The PSF (drawn on :data:`PSF_SIZE` pixels).

    Returns
    -------
    StampBatch
        ``4 * len(profiles) * len(hlrs)`` objects of flux 100, weights 1e6.
    """
    wcs = galsim_wcs(jacobian)
    psf_img = psf.drawImage(nx=PSF_SIZE, ny=PSF_SIZE, wcs=wcs).array
    rng = np.random.default_rng(seed)
    images, row0, col0 = [], [], []
    for prof in profiles:
        for hlr in hlrs:
            beta0 = rng.uniform(0, np.pi)
            offset = rng.uniform(-0.5, 0.5, size=2)
            for k in range(4):
                if prof == "exp":
                    gal = galsim.Exponential(half_light_radius=hlr, flux=100.0)
                else:
                    gal = galsim.DeVaucouleurs(half_light_radius=hlr, flux=100.0)
                beta = (beta0 + k * np.pi / 4) * galsim.radians
                gal = gal.shear(g=e_int, beta=beta).shear(g1=shear[0], g2=shear[1])
                img, r0, c0 = draw_stamp(galsim.Convolve(gal, psf), stamp, offset, wcs=wcs)
                images.append(img)
                row0.append(r0)
                col0.append(c0)
    images = np.array(images)
    return StampBatch.from_arrays(images, np.full(images.shape, 1e6), psf_img,
                                  jacobian=jacobian, row0=row0, col0=col0)


def star_batch(n: int, noise: float, seed: int = 5, flux: float = 100.0) -> StampBatch:
    """Noisy images of :data:`PSF` itself (stars) at random sub-pixel offsets.

    Parameters
    ----------
    n : int
        Number of stars.
    noise : float
        Gaussian pixel noise sigma (> 0).
    seed : int
    flux : float

    Returns
    -------
    StampBatch
        Ids ``1000..1000+n-1``.
    """
    psf_img = PSF.drawImage(nx=PSF_SIZE, ny=PSF_SIZE, scale=PIXEL_SCALE).array
    rng = np.random.default_rng(seed)
    images, row0, col0 = [], [], []
    for _ in range(n):
        img, r0, c0 = draw_stamp(PSF.withFlux(flux), STAMP, rng.uniform(-0.5, 0.5, size=2),
                                 scale=PIXEL_SCALE)
        images.append(img + rng.normal(0, noise, img.shape))
        row0.append(r0)
        col0.append(c0)
    images = np.array(images)
    return StampBatch.from_arrays(images, np.full(images.shape, 1 / noise**2), psf_img,
                                  row0=row0, col0=col0, ids=np.arange(n) + 1000)


def noise_batch(n: int, sigma: float, seed: int = 7,
                noise: np.ndarray | None = None) -> StampBatch:
    """Pure Gaussian noise stamps (no object) with the weights of ``sigma``.

    Parameters
    ----------
    n : int
    sigma : float
        Pixel noise sigma (> 0).
    seed : int
    noise : ndarray (n, 48, 48), optional
        A fixnoise field for the batch (the MEDS ``noise_cutouts``).

    Returns
    -------
    StampBatch
    """
    rng = np.random.default_rng(seed)
    images = rng.normal(0, sigma, (n, STAMP, STAMP))
    psf_img = PSF.drawImage(nx=PSF_SIZE, ny=PSF_SIZE, scale=PIXEL_SCALE).array
    return StampBatch.from_arrays(images, np.full(images.shape, 1 / sigma**2), psf_img,
                                  noise=noise)
