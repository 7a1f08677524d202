"""The estimator result, defined once, and the input normalisation shared by estimators.

Every estimator's numba kernel fills one record of :data:`RESULT_DTYPE` per object, by
field name (``res.e1 = ...``); the Python wrappers return the columns as a dict of
contiguous arrays (:func:`as_dict`) with the keys :data:`RESULT_KEYS`. The inputs of
every kernel are one :class:`Stamps`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: one object's estimator result: ``flags`` (bits of :mod:`mcalflow.flags`), ``e1, e2``
#: (the estimator's ellipticity), ``T`` (arcsec^2), ``flux`` (image units), ``s2n``,
#: the final centre ``row, col`` (zero-based pixels) and the world covariance ``Irr =
#: <v v>, Irc = <u v>, Icc = <u u>`` (arcsec^2)
RESULT_DTYPE = np.dtype(
    [("flags", np.int64)]
    + [(k, np.float64) for k in ("e1", "e2", "T", "flux", "s2n", "row", "col", "Irr", "Irc",
                                 "Icc")],
    align=True,
)
RESULT_KEYS: tuple[str, ...] = RESULT_DTYPE.names
#: the float fields (NaN where flagged, except ``row, col``: where the estimator ended)
VALUE_KEYS: tuple[str, ...] = RESULT_KEYS[1:]
#: the float fields a flagged result blanks
BLANKED_KEYS: tuple[str, ...] = tuple(k for k in VALUE_KEYS if k not in ("row", "col"))


class Stamps(NamedTuple):
    """The inputs of an estimator kernel: a batch of stamps (:func:`as_inputs`).

    Attributes
    ----------
    image, weight : float64 (N, ny, nx)
        Pixel values and inverse-variance weights (weight <= 0: ignored).
    jacobian : float64 (N, 2, 2)
        ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` in arcsec/pixel.
    row0, col0 : float64 (N,)
        Starting (or fixed) centres in zero-based pixels.
    """

    image: np.ndarray
    weight: np.ndarray
    jacobian: np.ndarray
    row0: np.ndarray
    col0: np.ndarray


def as_inputs(image, weight, jacobian, row0, col0) -> Stamps:
    """Contiguous float64 copies with the batched shapes checked.

    Parameters
    ----------
    image, weight : array_like (N, ny, nx)
    jacobian : array_like (N, 2, 2) or (2, 2)
        A single Jacobian is broadcast to every object.
    row0, col0 : array_like (N,) or scalar

    Returns
    -------
    Stamps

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
    return Stamps(image, weight, jacobian, per_object(row0, n, "row0"),
                  per_object(col0, n, "col0"))


def per_object(value, n: int, name: str) -> np.ndarray:
    """A scalar or (N,) value as a contiguous (N,) float64 array."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return np.ascontiguousarray(arr)


def new_result(n: int) -> np.ndarray:
    """``n`` records of :data:`RESULT_DTYPE`: flags 0, every float NaN."""
    res = np.zeros(n, dtype=RESULT_DTYPE)
    for key in VALUE_KEYS:
        res[key] = np.nan
    return res


def as_dict(res: np.ndarray) -> dict[str, np.ndarray]:
    """The result dict of the estimators: ``{key: contiguous (N,) array}`` of ``res``."""
    return {key: np.ascontiguousarray(res[key]) for key in RESULT_KEYS}
