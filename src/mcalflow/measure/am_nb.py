"""Numba kernel for adaptive moments (Bernstein & Jarvis 2002, section 3.1).

The weight is a Gaussian of covariance M and centre mu. Each iteration measures the
weighted centroid and covariance ``Cw`` of the image about the weight centre, moves
mu to the centroid and sets ``M <- 2 Cw``. For a Gaussian image of covariance C the
weighted covariance is ``(C^-1 + M^-1)^-1``, so the fixed point is ``M = C`` (in
general the fixed point is the adaptive-moment size of the object).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from mcalflow import flags as F
from mcalflow.measure.model_nb import (
    CHI2_MAX,
    MAX_BOX_CROSS,
    box_recurrences,
    col_range,
    flux_s2n_one,
    pixel_metric,
    row_range,
    world_to_pixel,
)
from mcalflow.measure.result_nb import finalize, set_moments

# |e| this close to 1 means a degenerate (line-like) weight: flag LOW_DET
MIN_ONE_MINUS_E2 = 1e-10




@njit(cache=True, nogil=True)
def _weighted_sums(image, weight, jac, rc, cc, Muu, Muv, Mvv):
    """Gaussian-weighted sums ``S, Su, Sv, Suu, Suv, Svv`` about the weight centre.

    Pixels outside ``chi2 < CHI2_MAX`` carry < 1e-13 of the weight; the sums run over
    the ellipse's bounding box (:func:`_box_sums`), or row by row over the ellipse for a
    very elongated weight.
    """
    ny, nx = image.shape
    Q00, Q01, Q11, ok = pixel_metric(jac, Muu, Muv, Mvv)
    if not ok:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    det = Q00 * Q11 - Q01 * Q01
    rho = abs(Q01) / math.sqrt(Q00 * Q11)
    if not (det > 0.0 and CHI2_MAX * rho / (1.0 - rho * rho) < MAX_BOX_CROSS):
        return _ellipse_sums(image, weight, jac, rc, cc, Q00, Q01, Q11)
    r_lo, r_hi = row_range(Q00, Q01, Q11, rc, ny)
    half = math.sqrt(CHI2_MAX * Q00 / det)
    c_lo = max(math.ceil(cc - half), 0.0)
    c_hi = min(math.floor(cc + half), nx - 1.0)
    if r_hi < r_lo or c_hi < c_lo:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return _box_sums(image, weight, jac, rc, cc, Q00, Q01, Q11, r_lo, r_hi, int(c_lo),
                     int(c_hi))


@njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def _box_sums(image, weight, jac, rc, cc, Q00, Q01, Q11, r_lo, r_hi, c_lo, c_hi):
    """Weighted sums over a box, with no exp or sqrt per row or pixel.

    ``exp(-chi2/2) = a(dr) B(dc) T(dr, dc)`` by the recurrences of
    :func:`~mcalflow.measure.model_nb.box_recurrences`. The pixel loop only adds into
    per-column accumulators (``k``, ``k dr``, ``k dr^2``), elementwise, so it
    vectorises; the six sums follow from them once, because ``(u, v)`` are linear in
    ``(dr, dc)``. (Reducing each row instead, as before, kept the loop scalar: 1.8x
    slower.)
    """
    n = c_hi - c_lo + 1
    work = np.empty((7, n))  # one allocation per call
    B, T, V, D, A0, A1, A2 = work[0], work[1], work[2], work[3], work[4], work[5], work[6]
    dc = c_lo - cc
    a, da, ha = box_recurrences(Q00, Q01, Q11, r_lo - rc, dc, B, T, V)
    for j in range(n):
        D[j] = dc + j
        A0[j] = 0.0
        A1[j] = 0.0
        A2[j] = 0.0
    for r in range(r_lo, r_hi + 1):
        dr = r - rc
        dr2 = dr * dr
        img = image[r, c_lo:c_hi + 1]
        wt = weight[r, c_lo:c_hi + 1]
        for j in range(n):
            x = img[j] * (a * B[j] * T[j])
            k = x if wt[j] > 0.0 else 0.0
            A0[j] += k
            A1[j] += dr * k
            A2[j] += dr2 * k
            T[j] *= V[j]
        a *= da
        da *= ha
    s0 = s1 = s2 = t0 = t1 = t2 = 0.0
    for j in range(n):
        s0 += A0[j]
        s1 += A1[j]
        s2 += A2[j]
        t0 += A0[j] * D[j]
        t1 += A1[j] * D[j]
        t2 += A0[j] * D[j] * D[j]
    # u = j00 dr + j01 dc, v = j10 dr + j11 dc
    j00, j01, j10, j11 = jac[0, 0], jac[0, 1], jac[1, 0], jac[1, 1]
    Su = j00 * s1 + j01 * t0
    Sv = j10 * s1 + j11 * t0
    Suu = j00 * j00 * s2 + 2.0 * j00 * j01 * t1 + j01 * j01 * t2
    Suv = j00 * j10 * s2 + (j00 * j11 + j01 * j10) * t1 + j01 * j11 * t2
    Svv = j10 * j10 * s2 + 2.0 * j10 * j11 * t1 + j11 * j11 * t2
    return s0, Su, Sv, Suu, Suv, Svv


@njit(cache=True, nogil=True)
def _ellipse_sums(image, weight, jac, rc, cc, Q00, Q01, Q11):
    """:func:`_weighted_sums` row by row over the ellipse (any shape; two exps per row)."""
    ny, nx = image.shape
    S = Su = Sv = Suu = Suv = Svv = 0.0
    j00, j01, j10, j11 = jac[0, 0], jac[0, 1], jac[1, 0], jac[1, 1]
    h = math.exp(-Q11)
    r_lo, r_hi = row_range(Q00, Q01, Q11, rc, ny)
    for r in range(r_lo, r_hi + 1):
        dr = r - rc
        c_lo, c_hi = col_range(Q00, Q01, Q11, dr, cc, nx)
        if c_hi < c_lo:
            continue
        # exp(-chi2/2) along the row by recurrence (chi2 is quadratic in dc): two
        # multiplies per pixel instead of an exp; relative drift ~1e-14 over a row
        dc = c_lo - cc
        f = math.exp(-0.5 * (Q00 * dr * dr + 2.0 * Q01 * dr * dc + Q11 * dc * dc))
        g = math.exp(-0.5 * (Q11 * (2.0 * dc + 1.0) + 2.0 * Q01 * dr))
        u = j00 * dr + j01 * dc
        v = j10 * dr + j11 * dc
        for c in range(c_lo, c_hi + 1):
            if weight[r, c] > 0.0:
                k = image[r, c] * f
                S += k
                Su += k * u
                Sv += k * v
                Suu += k * u * u
                Suv += k * u * v
                Svv += k * v * v
            f *= g
            g *= h
            u += j01
            v += j11
    return S, Su, Sv, Suu, Suv, Svv


class AdmomConfig(NamedTuple):
    """Iteration controls of adaptive moments (see :func:`mcalflow.measure.am.admom`).

    Attributes
    ----------
    maxiter : int
        Iteration limit (MAXIT beyond).
    tol : float
        Convergence tolerance on e1, e2, dT / T and the centroid step over sqrt(T).
    accelerate : bool
        Start with the Newton-like step (falls back to ``M <- 2 Cw`` when it stops
        contracting).
    """

    maxiter: int
    tol: float
    accelerate: bool


@njit(cache=True, nogil=True)
def round_weight(T_guess):
    """The default starting weight ``(Muu, Muv, Mvv, uc, vc)``: round, of size
    ``T_guess``, centred on the starting centre (world offset ``uc = vc = 0``)."""
    return 0.5 * T_guess, 0.0, 0.5 * T_guess, 0.0, 0.0


@njit(cache=True, nogil=True)
def starting_weight(jac, row0, col0, T_guess, max_shift, start):
    """Starting weight ``(Muu, Muv, Mvv, uc, vc)`` from ``start = (Irr, Irc, Icc, row,
    col)`` (a converged result on a nearby image: world covariance in arcsec^2, centre in
    pixels); ``(uc, vc)`` is the centre's world offset from ``(row0, col0)``.

    An unusable start (not finite, not positive definite, or centred beyond
    ``max_shift``) gives :func:`round_weight`, so NaN marks "no start" for one object.
    """
    Irr, Irc, Icc, row, col = start[0], start[1], start[2], start[3], start[4]
    dr = row - row0
    dc = col - col0
    uc = jac[0, 0] * dr + jac[0, 1] * dc
    vc = jac[1, 0] * dr + jac[1, 1] * dc
    T = Irr + Icc
    # the negated comparisons are False for NaN, which thus falls back to the round guess
    if not (
        Irr > 0.0 and Icc > 0.0
        and Irr * Icc - Irc * Irc > MIN_ONE_MINUS_E2 * 0.25 * T * T
        and uc * uc + vc * vc <= max_shift * max_shift
    ):
        return round_weight(T_guess)
    return Icc, Irc, Irr, uc, vc


@njit(cache=True, nogil=True)
def admom_one(image, weight, jac, row0, col0, T_guess, max_shift, conf, res, start=None):
    """Adaptive moments of one object from centre ``(row0, col0)`` and weight size
    ``T_guess`` (arcsec^2), the centroid held within ``max_shift`` (arcsec) of it.

    ``start``, optional, is a full starting weight ``(Irr, Irc, Icc, row, col)``
    (:func:`starting_weight`) that replaces the round ``T_guess`` at ``(row0, col0)``;
    ``max_shift`` stays measured from ``(row0, col0)``. Fills the record ``res``
    (:data:`~mcalflow.measure.result.RESULT_DTYPE`) and returns its flags; ``conf`` is
    an :class:`AdmomConfig`.
    """
    if start is None:
        w0 = round_weight(T_guess)
    else:
        w0 = starting_weight(jac, row0, col0, T_guess, max_shift, start)
    return admom_iterate(image, weight, jac, row0, col0, w0, max_shift, conf, res)[0]


@njit(cache=True, nogil=True)
def admom_iterate(image, weight, jac, row0, col0, w0, max_shift, conf, res):
    """The iteration of :func:`admom_one` from the weight ``w0 = (Muu, Muv, Mvv, uc, vc)``
    (:func:`round_weight`, :func:`starting_weight`); returns ``(flags, iterations)``, the
    number of weighted sums taken (0 without good pixels)."""
    maxiter, tol, accelerate = conf
    ny, nx = image.shape
    res.row = row0
    res.col = col0
    has_good = False
    for r in range(ny):
        for c in range(nx):
            if weight[r, c] > 0.0:
                has_good = True
                break
        if has_good:
            break
    if not has_good:
        return finalize(F.NO_GOOD_PIXELS, res, F.FIT_FAILED), 0

    # weight covariance and centre (world offset from (row0, col0))
    Muu, Muv, Mvv, uc, vc = w0
    flag = F.MAXIT
    prev_change = math.inf
    niter = 0
    for _ in range(maxiter):
        niter += 1
        dr0, dc0 = world_to_pixel(jac, uc, vc)
        rc = row0 + dr0
        cc = col0 + dc0
        S, Su, Sv, Suu, Suv, Svv = _weighted_sums(image, weight, jac, rc, cc, Muu, Muv, Mvv)
        if not S > 0.0:
            flag = F.NONPOS_FLUX
            break
        mu = Su / S
        mv = Sv / S
        # covariance about the centroid; at the fixed point mu = 0 anyway
        Cuu = Suu / S - mu * mu
        Cuv = Suv / S - mu * mv
        Cvv = Svv / S - mv * mv
        nMuu = 2.0 * Cuu
        nMuv = 2.0 * Cuv
        nMvv = 2.0 * Cvv
        step_u = mu
        step_v = mv
        if accelerate:
            # Newton-like step with the same fixed point: M^-1 <- Cw^-1 - M^-1 is exact in
            # one step for a Gaussian (Cw^-1 = C^-1 + M^-1), whereas M <- 2 Cw only halves
            # the error. Taken only when it keeps M positive definite and moderate.
            dw = Cuu * Cvv - Cuv * Cuv
            dm = Muu * Mvv - Muv * Muv
            if dw > 0.0 and dm > 0.0:
                Auu = Cvv / dw - Mvv / dm
                Avv = Cuu / dw - Muu / dm
                Auv = -Cuv / dw + Muv / dm
                da = Auu * Avv - Auv * Auv
                if da > 0.0 and Auu > 0.0:
                    aMuu = Avv / da
                    aMvv = Auu / da
                    aMuv = -Auv / da
                    ratio = (aMuu + aMvv) / (nMuu + nMvv)
                    if 0.25 < ratio < 4.0:
                        # centroid: for a Gaussian, mu = Cw C^-1 delta -> delta = (1 + C M^-1) mu
                        pu = (Mvv * mu - Muv * mv) / dm
                        pv = (-Muv * mu + Muu * mv) / dm
                        step_u = mu + aMuu * pu + aMuv * pv
                        step_v = mv + aMuv * pu + aMvv * pv
                        nMuu, nMuv, nMvv = aMuu, aMuv, aMvv
        T_new = nMuu + nMvv
        if not T_new > 0.0:
            flag = F.NONPOS_SIZE
            break
        det = nMuu * nMvv - nMuv * nMuv
        if not det > MIN_ONE_MINUS_E2 * 0.25 * T_new * T_new:
            flag = F.LOW_DET
            break
        T_old = Muu + Mvv
        de1 = (nMuu - nMvv) / T_new - (Muu - Mvv) / T_old
        de2 = 2.0 * nMuv / T_new - 2.0 * Muv / T_old
        dT = (T_new - T_old) / T_new
        Muu, Muv, Mvv = nMuu, nMuv, nMvv
        uc += step_u
        vc += step_v
        res.row = row0 + world_to_pixel(jac, uc, vc)[0]
        res.col = col0 + world_to_pixel(jac, uc, vc)[1]
        if (
            uc * uc + vc * vc > max_shift * max_shift
            or not (-0.5 <= res.row <= ny - 0.5)
            or not (-0.5 <= res.col <= nx - 0.5)
        ):
            flag = F.CEN_SHIFT
            break
        shift2 = (mu * mu + mv * mv) / T_new
        change = max(abs(de1), abs(de2), abs(dT), math.sqrt(shift2))
        if change > prev_change:
            # not contracting (noise, far from Gaussian): fall back to the plain,
            # more stable iteration for the rest of this object
            accelerate = False
        prev_change = change
        if abs(de1) < tol and abs(de2) < tol and abs(dT) < tol and shift2 < tol * tol:
            flag = 0
            break

    if flag == 0:
        set_moments(res, Mvv, Muv, Muu)
        flux, s2n = flux_s2n_one(image, weight, jac, res.row, res.col, Muu, Muv, Mvv)
        res.flux = flux
        res.s2n = s2n
    return finalize(flag, res, F.FIT_FAILED), niter


@njit(cache=True, nogil=True)
def admom_batch(stamps, T_guess, max_shift, conf, res, start=None, niter=None):
    """Run :func:`admom_one` on every object of ``stamps`` (a
    :class:`~mcalflow.measure.result.Stamps`) with its ``T_guess[i]`` and
    ``max_shift[i]`` (N,); fills the records ``res`` (N,) in place.

    ``start``, optional (N, 5): each object's starting weight ``(Irr, Irc, Icc, row,
    col)`` (:func:`starting_weight`; a NaN row starts from ``T_guess``). ``niter``,
    optional (N,) int64, receives each object's iteration count.
    """
    image, weight, jac, row0, col0 = stamps
    for i in range(image.shape[0]):
        if start is None:
            w0 = round_weight(T_guess[i])
        else:
            w0 = starting_weight(jac[i], row0[i], col0[i], T_guess[i], max_shift[i],
                                 start[i])
        _, k = admom_iterate(image[i], weight[i], jac[i], row0[i], col0[i], w0,
                             max_shift[i], conf, res[i])
        if niter is not None:
            niter[i] = k
