"""Numba kernels of :meth:`mcalflow.stamps.StampBatch.from_arrays`: per-object pixel checks.

One pass over each stamp instead of a dozen numpy passes (and their temporaries) over
the whole batch: validation was a third of a worker's cost beyond measuring.
"""

from __future__ import annotations

import numba
import numpy as np

# bit positions of the results of :func:`pixel_checks`
BAD_WEIGHT, BAD_IMAGE, NO_GOOD, EMPTY = 1, 2, 4, 8


@numba.njit(cache=True, nogil=True)
def pixel_checks(image: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Per object, which of the pixel problems :meth:`StampBatch.from_arrays` flags.

    Parameters
    ----------
    image, weight : ndarray (N, ny, nx) float64

    Returns
    -------
    ndarray (N,) int64
        OR of :data:`BAD_WEIGHT` (a non-finite or negative weight, taken as 0 below),
        :data:`BAD_IMAGE` (a non-finite pixel with weight > 0), :data:`NO_GOOD` (no
        weight > 0) and :data:`EMPTY` (every pixel with weight > 0 is 0).
    """
    n, ny, nx = image.shape
    out = np.zeros(n, dtype=np.int64)
    for i in range(n):
        bad_w = bad_pix = good = signal = False
        for r in range(ny):
            for c in range(nx):
                w = weight[i, r, c]
                if not (np.isfinite(w) and w >= 0.0):
                    bad_w = True
                elif w > 0.0:
                    good = True
                    v = image[i, r, c]
                    if not np.isfinite(v):
                        bad_pix = True
                    elif v != 0.0:
                        signal = True
        bits = 0
        if bad_w:
            bits |= BAD_WEIGHT
        if bad_pix:
            bits |= BAD_IMAGE
        if not good:
            bits |= NO_GOOD
        elif not signal:
            bits |= EMPTY
        out[i] = bits
    return out


@numba.njit(cache=True, nogil=True)
def all_finite(arr: np.ndarray) -> np.ndarray:
    """Per stamp of ``arr`` (N, ny, nx) float64: are all its pixels finite (N bools)."""
    n, ny, nx = arr.shape
    out = np.ones(n, dtype=np.bool_)
    for i in range(n):
        for r in range(ny):
            for c in range(nx):
                if not np.isfinite(arr[i, r, c]):
                    out[i] = False
                    break
            if not out[i]:
                break
    return out
