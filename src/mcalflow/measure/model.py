"""Gaussian pixel models: rendering and the one shared flux / S/N fit."""

from __future__ import annotations

import numpy as np

from mcalflow.measure.model_nb import flux_s2n_batch, render_batch
from mcalflow.measure.result import as_inputs, new_result, per_object


def render_gauss(
    shape: tuple[int, int],
    jacobian: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    Irr: np.ndarray,
    Irc: np.ndarray,
    Icc: np.ndarray,
    flux: np.ndarray,
) -> np.ndarray:
    """Pixel-centre sampled elliptical Gaussians.

    The value at pixel (r, c) is ``flux |det J| / (2 pi sqrt(det C)) exp(-d^T C^-1 d / 2)``
    with ``d = J (r - row, c - col)`` and ``C = [[Icc, Irc], [Irc, Irr]]`` in (u, v).

    Parameters
    ----------
    shape : (ny, nx)
        Stamp shape.
    jacobian : ndarray (N, 2, 2) or (2, 2)
        ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` in arcsec/pixel.
    row, col : ndarray (N,)
        Centres in zero-based pixels.
    Irr, Irc, Icc : ndarray (N,)
        World covariance in arcsec^2 (``Irr = <v v>``, ``Icc = <u u>``).
    flux : ndarray (N,)
        Total flux in image units.

    Returns
    -------
    ndarray (N, ny, nx)
        Zero beyond chi2 = 60 and for objects with invalid (non-finite or not
        positive-definite) parameters.
    """
    ny, nx = (int(s) for s in shape)
    n = np.asarray(row).reshape(-1).shape[0]
    jac = np.asarray(jacobian, dtype=np.float64)
    jac = np.ascontiguousarray(np.broadcast_to(jac, (n, 2, 2)) if jac.shape == (2, 2) else jac)
    if jac.shape != (n, 2, 2):
        raise ValueError(f"jacobian must be (N, 2, 2), got {jac.shape}")
    models = new_result(n)
    for a, name in ((row, "row"), (col, "col"), (Irr, "Irr"), (Irc, "Irc"), (Icc, "Icc"),
                    (flux, "flux")):
        models[name] = per_object(a, n, name)
    out = np.zeros((n, ny, nx))
    render_batch(out, jac, models)
    return out


def model_flux_s2n(
    image: np.ndarray,
    weight: np.ndarray,
    jacobian: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    Irr: np.ndarray,
    Irc: np.ndarray,
    Icc: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Flux and S/N of Gaussian models by linear least squares on the pixels.

    With ``m1`` the unit-flux model (see :func:`render_gauss`) and ``w`` the weight,
    ``flux = sum(w I m1) / sum(w m1^2)`` and ``s2n = sum(w I m1) / sqrt(sum(w m1^2))``,
    which equals ``sqrt(sum(w (flux m1)^2))`` (DESIGN.md 1.2). All estimators use this
    (through its numba kernel).

    Parameters
    ----------
    image, weight : ndarray (N, ny, nx)
    jacobian : ndarray (N, 2, 2) or (2, 2)
    row, col : ndarray (N,)
        Model centres in pixels.
    Irr, Irc, Icc : ndarray (N,)
        Model covariance in arcsec^2.

    Returns
    -------
    flux, s2n : ndarray (N,)
        NaN for invalid models.
    """
    stamps = as_inputs(image, weight, jacobian, row, col)
    n = stamps.image.shape[0]
    models = new_result(n)
    models["row"] = stamps.row0
    models["col"] = stamps.col0
    for a, name in ((Irr, "Irr"), (Irc, "Irc"), (Icc, "Icc")):
        models[name] = per_object(a, n, name)
    flux_s2n_batch(stamps.image, stamps.weight, stamps.jacobian, models)
    return np.ascontiguousarray(models["flux"]), np.ascontiguousarray(models["s2n"])
