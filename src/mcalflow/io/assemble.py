"""Build a StampBatch from stored arrays without disturbing stored PSF bits."""

from __future__ import annotations

import numpy as np

from mcalflow.stamps import StampBatch

_NORM_TOL = 1e-12  # a stored PSF this close to unit sum was normalised by mcalflow


def batch_from_stored(image, weight, psf, **arrays) -> StampBatch:
    """``StampBatch.from_arrays`` that keeps stored PSFs that are already normalised.

    StampBatch divides every PSF by its sum. For a PSF written by mcalflow that sum is
    1 to rounding, and dividing again would flip last bits, so a write/read round trip
    would not be exact. Such PSFs are kept as stored; all others are normalised.

    Parameters
    ----------
    image, weight, psf : ndarray
        As for :meth:`StampBatch.from_arrays`.
    **arrays
        Remaining :meth:`StampBatch.from_arrays` arguments.

    Returns
    -------
    StampBatch
    """
    batch = StampBatch.from_arrays(image, weight, psf, **arrays)
    raw = np.asarray(psf, dtype=np.float64)
    if raw.ndim != 3:
        return batch
    finite = np.all(np.isfinite(raw), axis=(1, 2))
    total = np.where(finite, raw.sum(axis=(1, 2)), np.nan)
    keep = finite & (np.abs(total - 1.0) < _NORM_TOL)
    if not keep.any():
        return batch
    return batch.with_arrays(psf=np.where(keep[:, None, None], raw, batch.psf))
