"""Maximum-likelihood Gaussian fit with a Gaussian kernel (paper appendix B)."""

from __future__ import annotations

import numpy as np

from mcalflow.measure.gauss_nb import (
    SIGMA_G,
    T_FLOOR_FRAC,
    GaussConfig,
    KernelMoments,
    gauss_batch,
)
from mcalflow.measure.result import as_dict, as_inputs, new_result, per_object

__all__ = ["fit_gauss", "SIGMA_G", "T_FLOOR_FRAC"]


def fit_gauss(
    image: np.ndarray,
    weight: np.ndarray,
    jacobian: np.ndarray,
    row0: np.ndarray,
    col0: np.ndarray,
    kernel_Irr: np.ndarray,
    kernel_Irc: np.ndarray,
    kernel_Icc: np.ndarray,
    guess: np.ndarray | None = None,
    maxiter: int = 200,
    tol: float = 1e-9,
) -> dict[str, np.ndarray]:
    """Fit an elliptical Gaussian convolved with a per-object Gaussian kernel.

    Levenberg-Marquardt on ``sum w (I - m)^2`` with m the Gaussian of covariance
    ``C_gal + C_kernel`` sampled at pixel centres, started from adaptive moments
    (``C_gal = C_am - C_kernel``, clipped to stay positive). Weak priors for stability
    (see :mod:`mcalflow.measure.gauss_nb`): Gaussian on g1, g2 with sigma
    ``SIGMA_G = 0.5``; a one-sided soft floor ``(T / (T_FLOOR_FRAC T_kernel))^2`` on
    T < 0. Converged when the undamped step is below ``tol`` in every parameter
    (centre in units of the model sigma, g absolute, T relative to T + T_kernel,
    flux relative).

    Parameters
    ----------
    image, weight : ndarray (N, ny, nx)
        Pixel values and inverse-variance weights.
    jacobian : ndarray (N, 2, 2) or (2, 2)
        ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` in arcsec/pixel.
    row0, col0 : ndarray (N,)
        Starting centre in zero-based pixels; also the adaptive-moment start.
    kernel_Irr, kernel_Irc, kernel_Icc : ndarray (N,) or float
        Kernel covariance in world arcsec^2 (``Irr = <v v>``, ``Icc = <u u>``); zeros
        fit an unconvolved Gaussian.
    guess : ndarray (N, 6), optional
        ``(row, col, g1, g2, T, flux)`` to start from instead of adaptive moments; rows
        with a NaN ``row`` start from adaptive moments, a flux <= 0 is re-estimated.
    maxiter : int
        Maximum Levenberg-Marquardt iterations (MAXIT beyond).
    tol : float
        Convergence tolerance on the parameter steps.

    Returns
    -------
    dict of ndarray (N,)
        ``flags, e1, e2, T, flux, s2n, row, col, Irr, Irc, Icc``: ``e1, e2`` are the
        reduced shear g1, g2 of the pre-kernel Gaussian, ``T`` and ``Irr, Irc, Icc`` its
        size and covariance; ``flux`` and ``s2n`` come from the convolved model.
        Flags: NO_GOOD_PIXELS, FIT_FAILED, MAXIT, NONPOS_SIZE (T <= 0), NONPOS_FLUX.
    """
    stamps = as_inputs(image, weight, jacobian, row0, col0)
    n = stamps.image.shape[0]
    kernel = KernelMoments(per_object(kernel_Irr, n, "kernel_Irr"),
                           per_object(kernel_Irc, n, "kernel_Irc"),
                           per_object(kernel_Icc, n, "kernel_Icc"))
    if guess is None:
        guess = np.full((n, 6), np.nan)
    guess = np.ascontiguousarray(guess, dtype=np.float64)
    if guess.shape != (n, 6):
        raise ValueError(f"guess must be (N, 6), got {guess.shape}")
    res = new_result(n)
    gauss_batch(stamps, kernel, guess, GaussConfig(int(maxiter), float(tol)), res)
    return as_dict(res)
