"""Moments with a fixed round Gaussian weight (ngmix ``wmom`` style)."""

from __future__ import annotations

import math

import numpy as np

from mcalflow.measure.result import as_dict, as_inputs, new_result
from mcalflow.measure.wmom_nb import wmom_batch

FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))


def wmom(
    image: np.ndarray,
    weight: np.ndarray,
    jacobian: np.ndarray,
    row0: np.ndarray,
    col0: np.ndarray,
    fwhm: float = 1.2,
) -> dict[str, np.ndarray]:
    """Second moments with a fixed round Gaussian weight centred at (row0, col0).

    ``Icc = sum(W I u u) / sum(W I)`` (likewise ``Irr`` with v v, ``Irc`` with u v),
    taken about the fixed centre, with ``W`` the weight function; pixels with weight
    <= 0 are ignored. ``flux`` and ``s2n`` use the weight Gaussian as the model.

    Parameters
    ----------
    image, weight : ndarray (N, ny, nx)
        Pixel values and inverse-variance weights.
    jacobian : ndarray (N, 2, 2) or (2, 2)
        ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` in arcsec/pixel.
    row0, col0 : ndarray (N,)
        Fixed weight centre in zero-based pixels (returned as ``row, col``).
    fwhm : float
        FWHM of the weight function in arcsec.

    Returns
    -------
    dict of ndarray (N,)
        ``flags, e1, e2, T, flux, s2n, row, col, Irr, Irc, Icc``; NaN where flagged
        (NO_GOOD_PIXELS, NONPOS_FLUX for ``sum(W I) <= 0``, NONPOS_SIZE for T <= 0).
        |e| > 1 is possible for noisy objects and is not flagged.
    """
    if not fwhm > 0:
        raise ValueError(f"fwhm must be positive, got {fwhm!r}")
    stamps = as_inputs(image, weight, jacobian, row0, col0)
    res = new_result(stamps.image.shape[0])
    sigma = fwhm * FWHM_TO_SIGMA
    wmom_batch(stamps, sigma * sigma, res)
    return as_dict(res)
