"""Numba kernel for fixed-weight moments: a round Gaussian weight, no iteration."""

from __future__ import annotations

from numba import njit

from mcalflow import flags as F
from mcalflow.measure.am_nb import _weighted_sums
from mcalflow.measure.model_nb import any_good, flux_s2n_one
from mcalflow.measure.result_nb import finalize, set_moments


@njit(cache=True, nogil=True)
def wmom_one(image, weight, jac, row0, col0, sigma2, res):
    """Weighted moments about (row0, col0) with weight variance sigma2 (arcsec^2).

    Fills the record ``res`` (:data:`~mcalflow.measure.result.RESULT_DTYPE`) and
    returns its flags.
    """
    res.row = row0
    res.col = col0
    if not any_good(weight):
        return finalize(F.NO_GOOD_PIXELS, res, F.FIT_FAILED)
    S, Su, Sv, Suu, Suv, Svv = _weighted_sums(image, weight, jac, row0, col0, sigma2, 0.0, sigma2)
    if not S > 0.0:
        return finalize(F.NONPOS_FLUX, res, F.FIT_FAILED)
    Icc = Suu / S
    Irc = Suv / S
    Irr = Svv / S
    T = Icc + Irr
    if not T > 0.0:
        return finalize(F.NONPOS_SIZE, res, F.FIT_FAILED)
    set_moments(res, Irr, Irc, Icc)
    flux, s2n = flux_s2n_one(image, weight, jac, row0, col0, sigma2, 0.0, sigma2)
    res.flux = flux
    res.s2n = s2n
    return finalize(0, res, F.FIT_FAILED)


@njit(cache=True, nogil=True)
def wmom_batch(stamps, sigma2, res):
    """Run :func:`wmom_one` on every object of ``stamps`` (a
    :class:`~mcalflow.measure.result.Stamps`); fills the records ``res`` (N,) in place."""
    image, weight, jac, row0, col0 = stamps
    for i in range(image.shape[0]):
        wmom_one(image[i], weight[i], jac[i], row0[i], col0[i], sigma2, res[i])
