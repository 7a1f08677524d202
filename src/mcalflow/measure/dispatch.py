"""One call to run any estimator on a stack of images, by its registry name.

The estimators of :data:`mcalflow.registry.ESTIMATORS` are the functions below, with one
signature: ``(image, weight, jacobian, row0, col0, kernel_moments, wmom_fwhm, start)``
(see :func:`run_estimator`), each calling its public estimator with what it uses.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mcalflow.measure.am import admom
from mcalflow.measure.gauss import fit_gauss
from mcalflow.measure.wmom import wmom
from mcalflow.registry import ESTIMATORS

#: ``(Irr, Irc, Icc)`` of the kernels' Gaussian fits, each (N,)
Moments = tuple[np.ndarray, np.ndarray, np.ndarray]


def run_estimator(
    name: str,
    image: np.ndarray,
    weight: np.ndarray,
    jacobian: np.ndarray,
    row0: np.ndarray,
    col0: np.ndarray,
    kernel_moments: Moments,
    wmom_fwhm: float = 1.2,
    start: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Measure shapes with estimator ``name``.

    Parameters
    ----------
    name : {"am", "wmom", "gauss"}
        A name of :data:`mcalflow.registry.ESTIMATORS`.
    image, weight : ndarray (N, ny, nx)
    jacobian : ndarray (N, 2, 2)
    row0, col0 : ndarray (N,)
        Starting (am, gauss) or fixed (wmom) centres.
    kernel_moments : tuple of ndarray (N,)
        ``(Irr, Irc, Icc)`` of the Gaussian fit to the reconvolution kernel; the
        ``gauss`` estimator convolves its model with it.
    wmom_fwhm : float
        FWHM of the fixed ``wmom`` weight in arcsec.
    start : mapping of ndarray (N,), optional
        A converged result on a nearby image of the same objects (``Irr, Irc, Icc, row,
        col, flags``) to start an iterative estimator from: ``am`` uses it
        (:func:`~mcalflow.measure.am.admom`), ``wmom`` (not iterative) and ``gauss``
        ignore it. It changes no fixed point, only the work to reach it.

    Returns
    -------
    dict of ndarray
        ``flags, e1, e2, T, flux, s2n, row, col, Irr, Irc, Icc``
        (:data:`~mcalflow.measure.result.RESULT_KEYS`).

    Raises
    ------
    McalflowValueError
        For a name that is not registered.
    """
    estimator = ESTIMATORS.load(name)
    return estimator(image, weight, jacobian, row0, col0, kernel_moments, wmom_fwhm, start)


def measure_am(image: np.ndarray, weight: np.ndarray, jacobian: np.ndarray,
               row0: np.ndarray, col0: np.ndarray, kernel_moments: Moments,
               wmom_fwhm: float,
               start: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """``am``: :func:`~mcalflow.measure.am.admom` with its defaults, from ``start``."""
    return admom(image, weight, jacobian, row0, col0, start=start)


def measure_wmom(image: np.ndarray, weight: np.ndarray, jacobian: np.ndarray,
                 row0: np.ndarray, col0: np.ndarray, kernel_moments: Moments,
                 wmom_fwhm: float,
                 start: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """``wmom``: :func:`~mcalflow.measure.wmom.wmom` of FWHM ``wmom_fwhm`` (a fixed
    weight: ``start`` is ignored)."""
    return wmom(image, weight, jacobian, row0, col0, fwhm=wmom_fwhm)


def measure_gauss(image: np.ndarray, weight: np.ndarray, jacobian: np.ndarray,
                  row0: np.ndarray, col0: np.ndarray, kernel_moments: Moments,
                  wmom_fwhm: float,
                  start: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """``gauss``: :func:`~mcalflow.measure.gauss.fit_gauss` convolved with the kernel's
    Gaussian ``kernel_moments = (Irr, Irc, Icc)`` (``start`` is ignored: the fit starts
    from its own adaptive moments)."""
    return fit_gauss(image, weight, jacobian, row0, col0, *kernel_moments)
