"""The fixnoise noise field (paper section 4.1), identical for every engine.

The field comes from the data when it can (MEDS ``noise_cutouts`` / Zarr ``noise``), so
paired simulations can negate it; otherwise it is drawn per object from ``(seed, id)``
so results do not depend on batching or worker count.

Engines apply metacal to the field *rotated by 90 degrees* and rotate back. Rotating,
shearing by g and rotating back is shearing by -g, and rotating the noise before
deconvolution is deconvolving by the PSF rotated the other way, so engines implement
the noise path as: deconvolve by the PSF rotated by -90 degrees (sky frame), shear by
-g, reconvolve by the (round) kernel. That is exact for any WCS, where a pixel-grid
``rot90`` is only exact for square, axis-aligned pixels.
"""

from __future__ import annotations

import numpy as np

#: rotation of the PSF (degrees, sky frame) in the noise path, see module docstring
NOISE_PSF_ROTATION_DEG = -90.0


def object_rng(seed: int, object_id: int) -> np.random.Generator:
    """Generator seeded by ``(seed, object id)`` only, whatever the batching."""
    mask = (1 << 64) - 1
    return np.random.default_rng(np.random.SeedSequence([int(seed) & mask, int(object_id) & mask]))


def fixnoise_fields(
    weight: np.ndarray, ids: np.ndarray, seed: int, noise: np.ndarray | None = None
) -> np.ndarray:
    """The fixnoise noise field of every object: the data's own, or drawn from ``(seed, id)``.

    Parameters
    ----------
    weight : ndarray (N, ny, nx)
        Inverse-variance weights; pixels with weight <= 0 use the object's median
        positive weight.
    ids : ndarray (N,)
        Object ids (with ``seed``, they fix the draw).
    seed : int
        Run seed.
    noise : ndarray (N, ny, nx), optional
        Noise images from the data; returned as they are when given.

    Returns
    -------
    ndarray (N, ny, nx)
    """
    if noise is not None:
        return np.asarray(noise, dtype=np.float64)
    out = np.empty(weight.shape, dtype=np.float64)
    for i, object_id in enumerate(ids):  # each object's own stream, written in place
        object_rng(seed, object_id).standard_normal(weight.shape[1:], out=out[i])
    # the sigma maps of the whole batch at once (the same products as object by object)
    good = weight > 0
    if good.all():
        out *= 1.0 / np.sqrt(weight)
        return out
    for i in range(len(out)):
        out[i] *= noise_sigma_map(weight[i])
    return out


def noise_sigma_map(weight: np.ndarray) -> np.ndarray:
    """Per-pixel noise sigma ``1/sqrt(w)``, median weight where ``w <= 0``."""
    good = weight > 0
    if good.all():  # the usual case: no median to take
        return 1.0 / np.sqrt(weight)
    if not good.any():
        return np.zeros(weight.shape)
    fill = np.median(weight[good])
    return 1.0 / np.sqrt(np.where(good, weight, fill))
