"""Numba kernels shared by every estimator: Gaussian pixel models, S/N and flux.

World offsets of pixel (r, c) from a centre (row, col) are ``(u, v) = J (r - row, c - col)``
with ``J = [[dudrow, dudcol], [dvdrow, dvdcol]]``. A Gaussian of world covariance
``C = [[Cuu, Cuv], [Cuv, Cvv]]`` (``Cuu = Icc``, ``Cvv = Irr``, ``Cuv = Irc``) and total
flux F has pixel value ``F |det J| / (2 pi sqrt(det C)) exp(-chi2 / 2)``.

Pixel loops only visit the ellipse ``chi2 < CHI2_MAX``: exp(-30) ~ 1e-13 is below
anything the sums can resolve, and it keeps mostly-empty padded stamps cheap.
"""

from __future__ import annotations

import math

from numba import njit

CHI2_MAX = 60.0


@njit(cache=True, nogil=True)
def pixel_metric(jac, Cuu, Cuv, Cvv):
    """Metric Q with ``chi2 = Q00 dr^2 + 2 Q01 dr dc + Q11 dc^2`` (pixel offsets).

    Returns ``(Q00, Q01, Q11, ok)``; ``ok`` is False if C is not positive definite.
    """
    det = Cuu * Cvv - Cuv * Cuv
    if not (det > 0.0 and Cuu > 0.0 and math.isfinite(det)):
        return 0.0, 0.0, 0.0, False
    Puu = Cvv / det
    Pvv = Cuu / det
    Puv = -Cuv / det
    a0 = jac[0, 0]  # du/drow
    b0 = jac[1, 0]  # dv/drow
    a1 = jac[0, 1]  # du/dcol
    b1 = jac[1, 1]  # dv/dcol
    Q00 = Puu * a0 * a0 + 2.0 * Puv * a0 * b0 + Pvv * b0 * b0
    Q01 = Puu * a0 * a1 + Puv * (a0 * b1 + a1 * b0) + Pvv * b0 * b1
    Q11 = Puu * a1 * a1 + 2.0 * Puv * a1 * b1 + Pvv * b1 * b1
    return Q00, Q01, Q11, True


@njit(cache=True, nogil=True)
def row_range(Q00, Q01, Q11, rc, ny):
    """First and last row touching the ellipse ``chi2 < CHI2_MAX`` centred on row rc."""
    det = Q00 * Q11 - Q01 * Q01
    half = math.sqrt(CHI2_MAX * Q11 / det)  # sqrt(chi2max * (Q^-1)_00)
    lo = max(math.ceil(rc - half), 0.0)
    hi = min(math.floor(rc + half), ny - 1.0)
    if not (lo <= hi):
        return 0, -1
    return int(lo), int(hi)


@njit(cache=True, nogil=True)
def col_range(Q00, Q01, Q11, dr, cc, nx):
    """First and last column inside the ellipse at row offset dr (centre column cc)."""
    disc = Q01 * Q01 * dr * dr - Q11 * (Q00 * dr * dr - CHI2_MAX)
    if disc <= 0.0:
        return 0, -1
    s = math.sqrt(disc)
    lo = max(math.ceil(cc + (-Q01 * dr - s) / Q11), 0.0)
    hi = min(math.floor(cc + (-Q01 * dr + s) / Q11), nx - 1.0)
    if not (lo <= hi):
        return 0, -1
    return int(lo), int(hi)


@njit(cache=True, nogil=True)
def flux_s2n_one(image, weight, jac, row, col, Cuu, Cuv, Cvv):
    """Linear least-squares amplitude and model S/N of one Gaussian model.

    With ``m1`` the unit-flux Gaussian, ``flux = sum(w I m1) / sum(w m1^2)`` and
    ``s2n = sum(w I m1) / sqrt(sum(w m1^2))``. Returns ``(nan, nan)`` if the model
    is invalid or has no overlap with positive-weight pixels.
    """
    ny, nx = image.shape
    Q00, Q01, Q11, ok = pixel_metric(jac, Cuu, Cuv, Cvv)
    if not ok:
        return math.nan, math.nan
    detj = abs(jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0])
    norm = detj / (2.0 * math.pi * math.sqrt(Cuu * Cvv - Cuv * Cuv))
    s_im = 0.0
    s_mm = 0.0
    r_lo, r_hi = row_range(Q00, Q01, Q11, row, ny)
    for r in range(r_lo, r_hi + 1):
        dr = r - row
        c_lo, c_hi = col_range(Q00, Q01, Q11, dr, col, nx)
        for c in range(c_lo, c_hi + 1):
            w = weight[r, c]
            if w <= 0.0:
                continue
            dc = c - col
            chi2 = Q00 * dr * dr + 2.0 * Q01 * dr * dc + Q11 * dc * dc
            m1 = norm * math.exp(-0.5 * chi2)
            s_im += w * image[r, c] * m1
            s_mm += w * m1 * m1
    if not s_mm > 0.0:
        return math.nan, math.nan
    return s_im / s_mm, s_im / math.sqrt(s_mm)


@njit(cache=True, nogil=True)
def render_one(out, jac, row, col, Cuu, Cuv, Cvv, flux):
    """Write a pixel-centre sampled Gaussian into ``out`` (zeros outside the ellipse)."""
    ny, nx = out.shape
    out[:, :] = 0.0
    Q00, Q01, Q11, ok = pixel_metric(jac, Cuu, Cuv, Cvv)
    if not (ok and math.isfinite(flux) and math.isfinite(row) and math.isfinite(col)):
        return False
    detj = abs(jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0])
    amp = flux * detj / (2.0 * math.pi * math.sqrt(Cuu * Cvv - Cuv * Cuv))
    r_lo, r_hi = row_range(Q00, Q01, Q11, row, ny)
    for r in range(r_lo, r_hi + 1):
        dr = r - row
        c_lo, c_hi = col_range(Q00, Q01, Q11, dr, col, nx)
        for c in range(c_lo, c_hi + 1):
            dc = c - col
            chi2 = Q00 * dr * dr + 2.0 * Q01 * dr * dc + Q11 * dc * dc
            out[r, c] = amp * math.exp(-0.5 * chi2)
    return True


@njit(cache=True, nogil=True)
def pixel_to_world(jac, dr, dc):
    """World offset (u, v) of a pixel offset (dr, dc)."""
    return jac[0, 0] * dr + jac[0, 1] * dc, jac[1, 0] * dr + jac[1, 1] * dc


@njit(cache=True, nogil=True)
def world_to_pixel(jac, u, v):
    """Pixel offset (dr, dc) of a world offset (u, v)."""
    det = jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0]
    return (jac[1, 1] * u - jac[0, 1] * v) / det, (-jac[1, 0] * u + jac[0, 0] * v) / det


@njit(cache=True, nogil=True)
def any_good(weight):
    """True if at least one pixel has positive weight."""
    ny, nx = weight.shape
    for r in range(ny):
        for c in range(nx):
            if weight[r, c] > 0.0:
                return True
    return False


@njit(cache=True, nogil=True)
def render_batch(out, jac, models):
    """Render Gaussian ``models[i]`` (``row, col, Irr, Irc, Icc, flux``) into ``out[i]``
    for every object (:func:`render_one`)."""
    for i in range(out.shape[0]):
        m = models[i]
        render_one(out[i], jac[i], m.row, m.col, m.Icc, m.Irc, m.Irr, m.flux)


@njit(cache=True, nogil=True)
def flux_s2n_batch(image, weight, jac, models):
    """Flux and S/N of every object's Gaussian model ``models[i]`` (``row, col, Irr, Irc,
    Icc``; :func:`flux_s2n_one`) into its ``flux`` and ``s2n``."""
    for i in range(image.shape[0]):
        m = models[i]
        m.flux, m.s2n = flux_s2n_one(image[i], weight[i], jac[i], m.row, m.col, m.Icc, m.Irc,
                                     m.Irr)
