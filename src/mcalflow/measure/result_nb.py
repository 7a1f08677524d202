"""Numba helpers that fill an estimator's result record.

The record is :data:`~mcalflow.measure.result.RESULT_DTYPE`; every estimator kernel
fills one per object by field name and ends with :func:`finalize`.
"""

from __future__ import annotations

import math

from numba import literal_unroll, njit

from mcalflow.measure.result import BLANKED_KEYS, VALUE_KEYS


@njit(cache=True, nogil=True)
def set_moments(res, Irr, Irc, Icc):
    """Store a world covariance and the shape it implies in the record ``res``.

    ``T = Icc + Irr``, ``e1 = (Icc - Irr) / T``, ``e2 = 2 Irc / T`` (arcsec^2 for the
    covariance and ``T``); the caller makes sure ``T > 0``.
    """
    T = Icc + Irr
    res.T = T
    res.e1 = (Icc - Irr) / T
    res.e2 = 2.0 * Irc / T
    res.Irr = Irr
    res.Irc = Irc
    res.Icc = Icc


@njit(cache=True, nogil=True)
def finalize(flag, res, fail_bit):
    """Blank a flagged result and make sure an unflagged one is finite; store the flags.

    ``res`` is a record of :data:`~mcalflow.measure.result.RESULT_DTYPE`; ``row`` and
    ``col`` are kept even when flagged so callers know where the estimator ended. A
    non-finite unflagged result (e.g. from NaN pixels) gets ``fail_bit``. Sets
    ``res.flags`` and returns it.
    """
    if flag == 0:
        for key in literal_unroll(VALUE_KEYS):
            if not math.isfinite(res[key]):
                flag = fail_bit
    if flag != 0:
        for key in literal_unroll(BLANKED_KEYS):
            res[key] = math.nan
    res.flags = flag
    return flag
