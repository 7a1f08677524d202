"""Adaptive moments (Bernstein & Jarvis 2002) without PSF correction."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mcalflow.measure.am_nb import AdmomConfig, admom_batch
from mcalflow.measure.result import as_dict, as_inputs, new_result, per_object

#: default starting size: a round Gaussian of sigma = 2 pixels, T = 2 sigma^2
T_GUESS_PIXELS2 = 8.0
#: default largest allowed centroid shift, in pixels (converted with the Jacobian)
MAX_SHIFT_PIXELS = 5.0


def admom(
    image: np.ndarray,
    weight: np.ndarray,
    jacobian: np.ndarray,
    row0: np.ndarray,
    col0: np.ndarray,
    T_guess: float | np.ndarray | None = None,
    maxiter: int = 200,
    tol: float = 1e-9,
    max_shift: float | np.ndarray | None = None,
    accelerate: bool = True,
    start: Mapping[str, np.ndarray] | None = None,
    return_niter: bool = False,
) -> dict[str, np.ndarray]:
    """Adaptive second moments of a batch of objects.

    Iterates a Gaussian weight to the fixed point ``M = 2 * weighted covariance``,
    moving its centre to the weighted centroid each step. Pixels with weight <= 0 are
    ignored; the weight map only masks (the Gaussian is the weight), so the result does
    not depend on the noise level. Used for galaxies and PSF images alike.

    Parameters
    ----------
    image, weight : ndarray (N, ny, nx)
        Pixel values and inverse-variance weights.
    jacobian : ndarray (N, 2, 2) or (2, 2)
        ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` in arcsec/pixel.
    row0, col0 : ndarray (N,)
        Starting centre in zero-based pixels (with ``start``: only the origin of
        ``max_shift``).
    T_guess : float or ndarray (N,), optional
        Starting ``T`` of the weight in arcsec^2; default a round Gaussian of
        sigma = 2 pixels. The fixed point does not depend on it.
    maxiter : int
        Iteration limit (MAXIT is set when reached).
    tol : float
        Convergence when the changes of e1, e2 and of T / T, and the centroid step
        over sqrt(T), are all below ``tol``.
    max_shift : float or ndarray (N,), optional
        Largest allowed centroid move from (row0, col0) in arcsec (CEN_SHIFT beyond);
        default 5 pixels.
    accelerate : bool
        Take the Newton-like step ``M^-1 <- Cw^-1 - M^-1`` (exact in one step for a
        Gaussian, same fixed point) when it keeps M positive definite; False gives the
        plain ``M <- 2 Cw`` iteration. Both converge to the same moments.
    start : mapping of ndarray (N,), optional
        A full starting weight per object instead of the round ``T_guess`` at
        ``(row0, col0)``: ``Irr, Irc, Icc`` (arcsec^2) and centre ``row, col``, e.g. the
        result of this function on a nearby image of the same objects (metacal's
        ``noshear`` for its sheared types). Objects whose start is not finite, not
        positive definite, centred beyond ``max_shift`` or, when the mapping has
        ``flags``, flagged start from ``T_guess``. ``max_shift`` is still measured from
        ``(row0, col0)``. The fixed point does not depend on the start, only the
        number of iterations: the iteration converges linearly (error x ~0.2 per
        step), so a start 100 times closer saves about 3 of ~12.
    return_niter : bool
        Add the iteration count of each object, ``niter`` (int64; 0 without good
        pixels), to the result.

    Returns
    -------
    dict of ndarray (N,)
        ``flags, e1, e2, T, flux, s2n, row, col, Irr, Irc, Icc``. ``Irr = <v v>``,
        ``Icc = <u u>``, ``Irc = <u v>`` of the converged weight (arcsec^2),
        ``e1 = (Icc - Irr) / T``, ``e2 = 2 Irc / T``; ``flux`` and ``s2n`` from the
        weight Gaussian as the model (:func:`mcalflow.measure.model.model_flux_s2n`).
        Float columns are NaN where flagged, except ``row, col`` (last centroid).
        With ``return_niter``, also ``niter``.
    """
    stamps = as_inputs(image, weight, jacobian, row0, col0)
    n = stamps.image.shape[0]
    pix_area = np.abs(np.linalg.det(stamps.jacobian)) if n else np.zeros(0)
    if T_guess is None:
        T_guess = T_GUESS_PIXELS2 * pix_area
    if max_shift is None:
        max_shift = MAX_SHIFT_PIXELS * np.sqrt(pix_area)
    T_guess = per_object(T_guess, n, "T_guess")
    max_shift = per_object(max_shift, n, "max_shift")
    res = new_result(n)
    niter = np.zeros(n, dtype=np.int64)
    admom_batch(stamps, T_guess, max_shift,
                AdmomConfig(int(maxiter), float(tol), bool(accelerate)), res,
                None if start is None else _start_array(start, n), niter)
    out = as_dict(res)
    if return_niter:
        out["niter"] = niter
    return out


def _start_array(start: Mapping[str, np.ndarray], n: int) -> np.ndarray:
    """The (N, 5) ``(Irr, Irc, Icc, row, col)`` starts of :func:`admom`; NaN rows (no
    start) where ``start["flags"]`` is set."""
    arr = np.stack([per_object(start[k], n, f"start[{k!r}]")
                    for k in ("Irr", "Irc", "Icc", "row", "col")], axis=1)
    if "flags" in start:
        arr[np.asarray(start["flags"]) != 0] = np.nan
    return arr
