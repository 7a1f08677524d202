"""The result dict every estimator returns, and input normalisation shared by them."""

from __future__ import annotations

import numpy as np

#: float columns of an estimator result, in the order the numba kernels fill them
VALUE_KEYS = ("e1", "e2", "T", "flux", "s2n", "row", "col", "Irr", "Irc", "Icc")
RESULT_KEYS = ("flags",) + VALUE_KEYS
# column indices used inside the kernels
I_E1, I_E2, I_T, I_FLUX, I_S2N, I_ROW, I_COL, I_IRR, I_IRC, I_ICC = range(len(VALUE_KEYS))


def as_inputs(image, weight, jacobian, row0, col0):
    """Contiguous float64 copies with the batched shapes checked.

    Raises
    ------
    ValueError
        For structural problems (shapes); per-object problems are flagged later.
    """
    image = np.ascontiguousarray(image, dtype=np.float64)
    if image.ndim != 3:
        raise ValueError(f"image must be (N, ny, nx), got shape {image.shape}")
    n = image.shape[0]
    weight = np.ascontiguousarray(weight, dtype=np.float64)
    if weight.shape != image.shape:
        raise ValueError(f"weight shape {weight.shape} must match image {image.shape}")
    jacobian = np.asarray(jacobian, dtype=np.float64)
    if jacobian.shape == (2, 2):
        jacobian = np.broadcast_to(jacobian, (n, 2, 2))
    if jacobian.shape != (n, 2, 2):
        raise ValueError(f"jacobian must be (N, 2, 2), got {jacobian.shape}")
    jacobian = np.ascontiguousarray(jacobian)
    return image, weight, jacobian, per_object(row0, n, "row0"), per_object(col0, n, "col0")


def per_object(value, n: int, name: str) -> np.ndarray:
    """A scalar or (N,) value as a contiguous (N,) float64 array."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return np.ascontiguousarray(arr)


def new_outputs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Zeroed flags and NaN-filled value array for the kernels to fill."""
    return np.zeros(n, dtype=np.int64), np.full((n, len(VALUE_KEYS)), np.nan)


def pack(flags: np.ndarray, values: np.ndarray) -> dict[str, np.ndarray]:
    """The standard result dict from the kernel outputs."""
    out = {"flags": flags}
    for i, key in enumerate(VALUE_KEYS):
        out[key] = np.ascontiguousarray(values[:, i])
    return out
