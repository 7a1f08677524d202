"""Missing data (paper section 7.2.3): replace masked pixels by the best-fit Gaussian.

Fourier transforms cannot skip pixels, so pixels with ``bmask != 0`` or zero weight are
filled with the adaptive-moments Gaussian fitted to the good pixels before metacal.
Optionally the mask is first made symmetric under a 90-degree rotation (square stamps),
so the replaced region carries no preferred direction.
"""

from __future__ import annotations

import numpy as np

from mcalflow import flags as F
from mcalflow.measure import fit_gauss, render_gauss


def replace_masked(
    image: np.ndarray,
    weight: np.ndarray,
    bmask: np.ndarray | None,
    jacobian: np.ndarray,
    row0: np.ndarray,
    col0: np.ndarray,
    symmetrize: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fill masked pixels with the maximum-likelihood Gaussian model.

    Parameters
    ----------
    image, weight : ndarray (N, ny, nx)
    bmask : ndarray (N, ny, nx) or None
    jacobian : ndarray (N, 2, 2)
    row0, col0 : ndarray (N,)
        Starting centres of the fit.
    symmetrize : bool
        OR the mask with its 90-degree rotation first (square stamps only).

    Returns
    -------
    image, weight : ndarray (N, ny, nx)
        Copies with masked pixels filled; the weight there is the object's median
        good weight, since the filled pixels are now valid input to metacal.
    mfrac : ndarray (N,)
        Fraction of pixels replaced.
    flags : ndarray (N,)
        METACAL_FAILURE where the model fit failed (masked pixels then hold zero).
    """
    mask = weight <= 0
    if bmask is not None:
        mask |= bmask != 0
    if symmetrize and image.shape[1] == image.shape[2]:
        mask |= np.rot90(mask, k=1, axes=(1, 2))
    mfrac = mask.mean(axis=(1, 2))
    flags = np.zeros(len(image), dtype=np.int64)
    image = np.where(mask, 0.0, image)
    weight = weight.copy()
    # an object with non-finite unmasked pixels is flagged BAD_IMAGE upstream and never
    # measured: fitting it would only feed NaN/inf to the Gaussian fit
    finite = np.isfinite(image).all(axis=(1, 2))
    todo = np.flatnonzero(mask.any(axis=(1, 2)) & (~mask).any(axis=(1, 2)) & finite)
    if len(todo) == 0:
        return image, weight, mfrac, flags

    sub_w = np.where(mask[todo], 0.0, weight[todo])
    # a maximum-likelihood fit, not adaptive moments: the adaptive weight is biased
    # by the missing pixels, while the ML Gaussian is exact for a Gaussian object
    zero = np.zeros(len(todo))
    res = fit_gauss(image[todo], sub_w, jacobian[todo], row0[todo], col0[todo], zero, zero, zero)
    model = render_gauss(image.shape[1:], jacobian[todo], res["row"], res["col"],
                         res["Irr"], res["Irc"], res["Icc"], res["flux"])
    for k, i in enumerate(todo):
        m = mask[i]
        good_w = weight[i][~m & (weight[i] > 0)]
        if res["flags"][k] != 0 or not np.all(np.isfinite(model[k][m])):
            flags[i] |= F.METACAL_FAILURE
            continue
        image[i][m] = model[k][m]
        if good_w.size:
            weight[i][m] = np.median(good_w)
    return image, weight, mfrac, flags
