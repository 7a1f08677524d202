"""The GalSim reference engine: InterpolatedImage, deconvolve, shear, reconvolve.

Per object: the image and the PSF become ``InterpolatedImage`` profiles with a
Lanczos-15 x interpolant (accurate to well below 1e-4 for well-sampled data), the PSF
is deconvolved, the result sheared about the object centre, reconvolved by the kernel
and drawn with ``method="no_pixel"`` (the PSF image already contains the pixel). This
engine is slow and simple on purpose: the fast engine is checked against it.
"""

from __future__ import annotations

import galsim
import numpy as np

from mcalflow.config import TYPE_SHEARS, MetacalConfig
from mcalflow.metacal.fixnoise import NOISE_PSF_ROTATION_DEG
from mcalflow.metacal.kernels import X_INTERPOLANT, Kernels, galsim_kernel
from mcalflow.metacal.wcs import center_offset, galsim_wcs
from mcalflow.stamps import StampBatch

#: kvalue_accuracy well below GalSim's 1e-5: on a non-axis-aligned WCS GalSim zeroes
#: k values below it, a visible (~1e-3 sigma) cut in the reconvolved image
GSPARAMS = galsim.GSParams(maxk_threshold=1e-4, folding_threshold=1e-3, kvalue_accuracy=1e-8)


def metacal_galsim(
    batch: StampBatch,
    kernels: Kernels,
    config: MetacalConfig,
    noise: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Metacal images of a batch with GalSim, object by object.

    The :class:`~mcalflow.metacal.engine.Engine` contract (parameters and returns are
    documented there); ``ok`` is False where GalSim raised for that object.
    """
    image = batch.image
    n, ny, nx = image.shape
    types, step = config.types, config.step
    out = np.zeros((len(types), n, ny, nx))
    ok = np.ones(n, dtype=bool)
    for i in range(n):
        try:
            out[:, i] = _one(image[i], batch.psf[i], batch.jacobian[i], batch.row0[i],
                             batch.col0[i], batch.psf_row0[i], batch.psf_col0[i], kernels, i,
                             types, step, None if noise is None else noise[i])
        except (galsim.GalSimError, ValueError, RuntimeError, ZeroDivisionError):
            ok[i] = False
    return out, ok


def _one(image, psf, jac, row0, col0, psf_row0, psf_col0, kernels, i, types, step, noise):
    wcs = galsim_wcs(jac)
    offset = center_offset(image.shape, row0, col0)
    psf_ii = galsim.InterpolatedImage(
        galsim.Image(psf, wcs=wcs), x_interpolant=X_INTERPOLANT, gsparams=GSPARAMS,
        offset=center_offset(psf.shape, psf_row0, psf_col0),
    )
    kernel = galsim_kernel(kernels, i, jac).withGSParams(GSPARAMS)
    result = np.empty((len(types),) + image.shape)
    gal = _deconvolved(image, wcs, offset, psf_ii)
    paths = [(gal, 1.0)]
    if noise is not None:
        noise_psf = psf_ii.rotate(NOISE_PSF_ROTATION_DEG * galsim.degrees)
        paths.append((_deconvolved(noise, wcs, offset, noise_psf), -1.0))
    canvas = galsim.Image(image.shape[1], image.shape[0], wcs=wcs, dtype=np.float64)
    for j, t in enumerate(types):
        s1, s2 = TYPE_SHEARS[t]
        total = np.zeros(image.shape)
        for obj, sign in paths:
            sheared = obj.shear(g1=sign * s1 * step, g2=sign * s2 * step) if t != "noshear" else obj
            galsim.Convolve(sheared, kernel, gsparams=GSPARAMS).drawImage(
                image=canvas, method="no_pixel", offset=offset
            )
            total += canvas.array
        result[j] = total
    return result


def _deconvolved(arr, wcs, offset, psf_ii) -> galsim.GSObject:
    """The image as a profile centred on the object, with the PSF divided out."""
    ii = galsim.InterpolatedImage(
        galsim.Image(arr, wcs=wcs), x_interpolant=X_INTERPOLANT, offset=offset, gsparams=GSPARAMS
    )
    return galsim.Convolve(ii, galsim.Deconvolve(psf_ii), gsparams=GSPARAMS)
