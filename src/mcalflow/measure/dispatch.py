"""One call to run any estimator on a stack of images."""

from __future__ import annotations

import numpy as np

from mcalflow.errors import McalflowValueError


def run_estimator(
    name: str,
    image: np.ndarray,
    weight: np.ndarray,
    jacobian: np.ndarray,
    row0: np.ndarray,
    col0: np.ndarray,
    kernel_moments: tuple[np.ndarray, np.ndarray, np.ndarray],
    wmom_fwhm: float = 1.2,
) -> dict[str, np.ndarray]:
    """Measure shapes with estimator ``name``.

    Parameters
    ----------
    name : {"am", "wmom", "gauss"}
    image, weight : ndarray (N, ny, nx)
    jacobian : ndarray (N, 2, 2)
    row0, col0 : ndarray (N,)
        Starting (am, gauss) or fixed (wmom) centres.
    kernel_moments : tuple of ndarray (N,)
        ``(Irr, Irc, Icc)`` of the Gaussian fit to the reconvolution kernel; the
        ``gauss`` estimator convolves its model with it.
    wmom_fwhm : float
        FWHM of the fixed ``wmom`` weight in arcsec.

    Returns
    -------
    dict of ndarray
        ``flags, e1, e2, T, flux, s2n, row, col, Irr, Irc, Icc``.
    """
    from mcalflow.measure import admom, fit_gauss, wmom

    if name == "am":
        return admom(image, weight, jacobian, row0, col0)
    if name == "wmom":
        return wmom(image, weight, jacobian, row0, col0, fwhm=wmom_fwhm)
    if name == "gauss":
        return fit_gauss(image, weight, jacobian, row0, col0, *kernel_moments)
    raise McalflowValueError("unknown estimator", name, ["am", "wmom", "gauss"])
