"""Numba kernel for fixed-weight moments: a round Gaussian weight, no iteration."""

from __future__ import annotations

from numba import njit

from mcalflow import flags as F
from mcalflow.measure.am_nb import _weighted_sums
from mcalflow.measure.model_nb import any_good, finalize, flux_s2n_one
from mcalflow.measure.result import (
    I_COL,
    I_E1,
    I_E2,
    I_FLUX,
    I_ICC,
    I_IRC,
    I_IRR,
    I_ROW,
    I_S2N,
    I_T,
)


@njit(cache=True, nogil=True)
def wmom_one(image, weight, jac, row0, col0, sigma2, res):
    """Weighted moments about (row0, col0) with weight variance sigma2 (arcsec^2)."""
    res[I_ROW] = row0
    res[I_COL] = col0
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
    res[I_T] = T
    res[I_E1] = (Icc - Irr) / T
    res[I_E2] = 2.0 * Irc / T
    res[I_IRR] = Irr
    res[I_IRC] = Irc
    res[I_ICC] = Icc
    flux, s2n = flux_s2n_one(image, weight, jac, row0, col0, sigma2, 0.0, sigma2)
    res[I_FLUX] = flux
    res[I_S2N] = s2n
    return finalize(0, res, F.FIT_FAILED)


@njit(cache=True, nogil=True)
def wmom_batch(image, weight, jac, row0, col0, sigma2, flags, out):
    """Run :func:`wmom_one` on every object (outputs filled in place)."""
    for i in range(image.shape[0]):
        flags[i] = wmom_one(image[i], weight[i], jac[i], row0[i], col0[i], sigma2, out[i])
