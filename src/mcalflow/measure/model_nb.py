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

import numpy as np
from numba import njit

CHI2_MAX = 60.0
#: beyond this |cross term| of chi2 in the bounding box (a weight with axis ratio below
#: ~0.15) the box recurrences could overflow: sum row by row over the ellipse instead
MAX_BOX_CROSS = 300.0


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


@njit(cache=True, nogil=True, inline="always")
def box_recurrences(Q00, Q01, Q11, dr, dc, B, T, V):
    """Start the exp-free evaluation of ``exp(-chi2 / 2) = a(dr) B(dc) T(dr, dc)`` over
    a box whose first row and column are at offsets ``dr``, ``dc`` from the centre.

    Fills, for the box's columns ``j``, ``B[j] = exp(-Q11 dc_j^2 / 2)``, ``T[j] =
    exp(-Q01 dr dc_j)`` (the first row's) and ``V[j] = exp(-Q01 dc_j)`` (``T *= V``
    moves T down one row), by multiplicative recurrences: their ratios are geometric,
    so no exp per pixel (relative drift ~1e-14). Returns ``(a, da, ha)``: ``a =
    exp(-Q00 dr^2 / 2)`` of the first row, and the recurrence ``a *= da; da *= ha`` for
    the next.
    """
    b = math.exp(-0.5 * Q11 * dc * dc)
    db = math.exp(-0.5 * Q11 * (2.0 * dc + 1.0))
    hb = math.exp(-Q11)
    v = math.exp(-Q01 * dc)
    dv = math.exp(-Q01)
    t = math.exp(-Q01 * dr * dc)
    dt = math.exp(-Q01 * dr)
    for j in range(len(B)):
        B[j] = b
        V[j] = v
        T[j] = t
        b *= db
        db *= hb
        v *= dv
        t *= dt
    return (math.exp(-0.5 * Q00 * dr * dr), math.exp(-0.5 * Q00 * (2.0 * dr + 1.0)),
            math.exp(-Q00))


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
    det = Q00 * Q11 - Q01 * Q01
    rho = abs(Q01) / math.sqrt(Q00 * Q11)
    if det > 0.0 and CHI2_MAX * rho / (1.0 - rho * rho) < MAX_BOX_CROSS:
        s_im, s_mm = _flux_sums_box(image, weight, row, col, Q00, Q01, Q11)
    else:
        s_im, s_mm = _flux_sums_rows(image, weight, row, col, Q00, Q01, Q11)
    s_im *= norm
    s_mm *= norm * norm
    if not s_mm > 0.0:
        return math.nan, math.nan
    return s_im / s_mm, s_im / math.sqrt(s_mm)


@njit(cache=True, nogil=True)
def _flux_sums_rows(image, weight, row, col, Q00, Q01, Q11):
    """``sum(w I g)`` and ``sum(w g^2)`` with ``g = exp(-chi2 / 2)`` over the ellipse,
    one exp per pixel (any shape)."""
    ny, nx = image.shape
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
            g = math.exp(-0.5 * (Q00 * dr * dr + 2.0 * Q01 * dr * dc + Q11 * dc * dc))
            s_im += w * image[r, c] * g
            s_mm += w * g * g
    return s_im, s_mm


@njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def _flux_sums_box(image, weight, row, col, Q00, Q01, Q11):
    """:func:`_flux_sums_rows` over the same pixels (each row's chord of the ellipse)
    without an exp per pixel (:func:`box_recurrences` across the ellipse's bounding
    box), added into per-column accumulators so that the pixel loop vectorises."""
    ny, nx = image.shape
    r_lo, r_hi = row_range(Q00, Q01, Q11, row, ny)
    det = Q00 * Q11 - Q01 * Q01
    half = math.sqrt(CHI2_MAX * Q00 / det)
    b_lo = int(max(math.ceil(col - half), 0.0))
    b_hi = int(min(math.floor(col + half), nx - 1.0))
    if r_hi < r_lo or b_hi < b_lo:
        return 0.0, 0.0
    work = np.zeros((5, b_hi - b_lo + 1))  # one allocation per call
    B, T, V, AI, AM = work[0], work[1], work[2], work[3], work[4]
    a, da, ha = box_recurrences(Q00, Q01, Q11, r_lo - row, b_lo - col, B, T, V)
    n = len(B)
    for r in range(r_lo, r_hi + 1):
        c_lo, c_hi = col_range(Q00, Q01, Q11, r - row, col, nx)
        lo = max(c_lo, b_lo) - b_lo
        hi = min(c_hi, b_hi) - b_lo
        img = image[r, b_lo:b_hi + 1]
        wt = weight[r, b_lo:b_hi + 1]
        for j in range(lo, hi + 1):
            w = wt[j]
            g = a * B[j] * T[j]
            wg = w * g
            AI[j] += (wg * img[j]) if w > 0.0 else 0.0
            AM[j] += (wg * g) if w > 0.0 else 0.0
        for j in range(n):
            T[j] *= V[j]
        a *= da
        da *= ha
    s_im = 0.0
    s_mm = 0.0
    for j in range(n):
        s_im += AI[j]
        s_mm += AM[j]
    return s_im, s_mm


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
