"""Numba kernel: maximum-likelihood elliptical Gaussian convolved with a Gaussian kernel.

Parameters ``p = (u0, v0, g1, g2, T, F)``: centre as a world offset (arcsec) from
(row0, col0), reduced shear, ``T`` of the pre-kernel Gaussian and its total flux. The
galaxy covariance is ``C = T/2 [[1 + e1, e2], [e2, 1 - e1]]`` in (u, v) with the
distortion ``e = 2 g / (1 + |g|^2)``; the model is a Gaussian of covariance C + K
sampled at pixel centres. Levenberg-Marquardt on ``chi2 = sum w (I - m)^2`` plus prior
residuals (weak, for stability only):

- ``g_i / SIGMA_G`` for i = 1, 2 (a Gaussian prior on each shear component);
- ``(T - 0) / (T_FLOOR_FRAC * T_k)`` when T < 0 (a one-sided soft floor; T may still
  go negative as long as C + K is positive definite, and is then flagged);

where T_k is the kernel T (or the adaptive-moment T when there is no kernel).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import literal_unroll, njit

from mcalflow import flags as F
from mcalflow.measure.am_nb import AdmomConfig, admom_one
from mcalflow.measure.model_nb import (
    any_good,
    col_range,
    flux_s2n_one,
    pixel_metric,
    row_range,
    world_to_pixel,
)
from mcalflow.measure.result import RESULT_DTYPE, VALUE_KEYS
from mcalflow.measure.result_nb import finalize

SIGMA_G = 0.5
T_FLOOR_FRAC = 0.1
MAX_G = 0.999  # |g| must stay below this (the shape derivative vanishes at |g| = 1)
NPAR = 6
LAMBDA0 = 1e-3
LAMBDA_MAX = 1e12
# Gauss-Newton hands over to the Newton polish once its predicted chi2 decrease is
# below this (relative): far below anything statistically meaningful
CHI2_RESOLUTION = 1e-9
POLISH_ITER = 6
POLISH_START = 0.1  # predicted GN chi2 decrease below which Newton polishing starts
FD_STEP = 1e-7  # finite-difference step for the Hessian, in parameter scale units


@njit(cache=True, nogil=True)
def _cov(g1, g2, T, d):
    """Galaxy covariance (Cuu, Cuv, Cvv); d[k] = (dCuu, dCuv, dCvv)/dp for g1, g2, T."""
    den = 1.0 + g1 * g1 + g2 * g2
    e1 = 2.0 * g1 / den
    e2 = 2.0 * g2 / den
    den2 = den * den
    de1_dg1 = 2.0 * (1.0 - g1 * g1 + g2 * g2) / den2
    de1_dg2 = -4.0 * g1 * g2 / den2
    de2_dg1 = de1_dg2
    de2_dg2 = 2.0 * (1.0 + g1 * g1 - g2 * g2) / den2
    h = 0.5 * T
    d[0, 0] = h * de1_dg1
    d[0, 1] = h * de2_dg1
    d[0, 2] = -h * de1_dg1
    d[1, 0] = h * de1_dg2
    d[1, 1] = h * de2_dg2
    d[1, 2] = -h * de1_dg2
    d[2, 0] = 0.5 * (1.0 + e1)
    d[2, 1] = 0.5 * e2
    d[2, 2] = 0.5 * (1.0 - e1)
    return h * (1.0 + e1), h * e2, h * (1.0 - e1)


@njit(cache=True, nogil=True)
def _valid(p, Ku, Kuv, Kv, d):
    """Total covariance (Tuu, Tuv, Tvv) and whether p is inside the allowed domain."""
    g2sum = p[2] * p[2] + p[3] * p[3]
    Cuu, Cuv, Cvv = _cov(p[2], p[3], p[4], d)
    Tuu = Cuu + Ku
    Tuv = Cuv + Kuv
    Tvv = Cvv + Kv
    ok = (
        g2sum < MAX_G * MAX_G
        and Tuu > 0.0
        and Tuu * Tvv - Tuv * Tuv > 0.0
        and math.isfinite(p[0] + p[1] + p[4] + p[5])
    )
    return Tuu, Tuv, Tvv, ok


@njit(cache=True, nogil=True)
def _prior(p, sig_T):
    """chi2 of the prior residuals at p."""
    c = (p[2] * p[2] + p[3] * p[3]) / (SIGMA_G * SIGMA_G)
    if p[4] < 0.0:
        c += (p[4] / sig_T) ** 2
    return c


@njit(cache=True, nogil=True)
def _row_model(jac, row0, col0, p, Ku, Kuv, Kv, d):
    """Everything needed to evaluate the model: (ok, P, pixel metric, centre, amp)."""
    Tuu, Tuv, Tvv, ok = _valid(p, Ku, Kuv, Kv, d)
    det = Tuu * Tvv - Tuv * Tuv
    if not ok:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    Q00, Q01, Q11, _ = pixel_metric(jac, Tuu, Tuv, Tvv)
    dr, dc = world_to_pixel(jac, p[0], p[1])
    detj = abs(jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0])
    norm = detj / (2.0 * math.pi * math.sqrt(det))
    return (True, Tvv / det, -Tuv / det, Tuu / det, Q00, Q01, Q11, row0 + dr, col0 + dc,
            norm, 0.0)


@njit(cache=True, nogil=True)
def _linearize(image, weight, jac, row0, col0, p, Ku, Kuv, Kv, sig_T, H, b, d, mod,
               want_H=True):
    """Data term ``S = sum w m (m - 2 I)`` at p (chi2 = sum w I^2 + S + prior).

    Also fills ``H = J^T J``, ``b = J^T r`` (prior included) and stores the model in
    ``mod`` for the exact chi2 differences of :func:`_delta_chi2`. ``want_H=False``
    skips H (the finite-difference Hessian only needs b).
    """
    ok, Puu, Puv, Pvv, Q00, Q01, Q11, rc, cc, norm, _ = _row_model(
        jac, row0, col0, p, Ku, Kuv, Kv, d)
    H[:, :] = 0.0
    b[:] = 0.0
    mod[:, :] = 0.0
    grad = np.empty(NPAR)
    j00, j01, j10, j11 = jac[0, 0], jac[0, 1], jac[1, 0], jac[1, 1]
    ny, nx = image.shape
    flux = p[5]
    S = 0.0
    h = math.exp(-Q11)
    r_lo, r_hi = row_range(Q00, Q01, Q11, rc, ny)
    for r in range(r_lo, r_hi + 1):
        dr = r - rc
        c_lo, c_hi = col_range(Q00, Q01, Q11, dr, cc, nx)
        if c_hi < c_lo:
            continue
        dc = c_lo - cc
        # exp(-chi2 / 2) by recurrence along the row (chi2 is quadratic in dc)
        f = math.exp(-0.5 * (Q00 * dr * dr + 2.0 * Q01 * dr * dc + Q11 * dc * dc))
        g = math.exp(-0.5 * (Q11 * (2.0 * dc + 1.0) + 2.0 * Q01 * dr))
        du = j00 * dr + j01 * dc
        dv = j10 * dr + j11 * dc
        for c in range(c_lo, c_hi + 1):
            w = weight[r, c]
            m1 = norm * f
            m = flux * m1
            mod[r, c] = m
            if w > 0.0:
                resid = image[r, c] - m
                S += w * m * (m - 2.0 * image[r, c])
                au = Puu * du + Puv * dv
                av = Puv * du + Pvv * dv
                # d log m / d(Cuu, Cuv, Cvv) of the total covariance
                Lu = 0.5 * (au * au - Puu)
                Luv = au * av - Puv
                Lv = 0.5 * (av * av - Pvv)
                grad[0] = m * au
                grad[1] = m * av
                for k in range(3):
                    grad[2 + k] = m * (d[k, 0] * Lu + d[k, 1] * Luv + d[k, 2] * Lv)
                grad[5] = m1
                if want_H:
                    for i in range(NPAR):
                        wg = w * grad[i]
                        b[i] += wg * resid
                        for j in range(i, NPAR):
                            H[i, j] += wg * grad[j]
                else:
                    wr = w * resid
                    for i in range(NPAR):
                        b[i] += wr * grad[i]
            f *= g
            g *= h
            du += j01
            dv += j11
    # priors as extra residuals r = -(x / sigma), dr/dx = 1 / sigma
    ig2 = 1.0 / (SIGMA_G * SIGMA_G)
    H[2, 2] += ig2
    H[3, 3] += ig2
    b[2] -= p[2] * ig2
    b[3] -= p[3] * ig2
    if p[4] < 0.0:
        H[4, 4] += 1.0 / (sig_T * sig_T)
        b[4] -= p[4] / (sig_T * sig_T)
    for i in range(NPAR):
        for j in range(i):
            H[i, j] = H[j, i]
    return S


@njit(cache=True, nogil=True)
def _delta_chi2(image, weight, jac, row0, col0, p, Ku, Kuv, Kv, sig_T, p_old, d, mod):
    """chi2(p) - chi2(p_old), summed term by term so it stays exact near the optimum.

    Per pixel ``(I - m)^2 - (I - m_old)^2 = (m_old - m)(2 I - m_old - m)``; ``mod``
    holds m_old (zero outside its ellipse). Returns inf outside the allowed domain.
    """
    ok, Puu, Puv, Pvv, Q00, Q01, Q11, rc, cc, norm, _ = _row_model(
        jac, row0, col0, p, Ku, Kuv, Kv, d)
    if not ok:
        return math.inf
    ny, nx = image.shape
    amp = p[5] * norm
    h = math.exp(-Q11)
    delta = 0.0
    for r in range(ny):
        dr = r - rc
        c_lo, c_hi = col_range(Q00, Q01, Q11, dr, cc, nx)
        if c_hi >= c_lo:
            dc = c_lo - cc
            f = math.exp(-0.5 * (Q00 * dr * dr + 2.0 * Q01 * dr * dc + Q11 * dc * dc))
            g = math.exp(-0.5 * (Q11 * (2.0 * dc + 1.0) + 2.0 * Q01 * dr))
        for c in range(nx):
            w = weight[r, c]
            m = 0.0
            if c_lo <= c <= c_hi:
                m = amp * f
                f *= g
                g *= h
            mo = mod[r, c]
            if w > 0.0 and (m != 0.0 or mo != 0.0):
                delta += w * (mo - m) * (2.0 * image[r, c] - mo - m)
    return delta + _prior(p, sig_T) - _prior(p_old, sig_T)


@njit(cache=True, nogil=True)
def _solve(A, b, x):
    """Solve A x = b (small dense, partial pivoting); False if singular."""
    n = b.shape[0]
    M = A.copy()
    y = b.copy()
    for k in range(n):
        piv = k
        big = abs(M[k, k])
        for i in range(k + 1, n):
            if abs(M[i, k]) > big:
                big = abs(M[i, k])
                piv = i
        if not big > 0.0 or not math.isfinite(big):
            return False
        if piv != k:
            for j in range(n):
                M[k, j], M[piv, j] = M[piv, j], M[k, j]
            y[k], y[piv] = y[piv], y[k]
        for i in range(k + 1, n):
            f = M[i, k] / M[k, k]
            for j in range(k, n):
                M[i, j] -= f * M[k, j]
            y[i] -= f * y[k]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for j in range(i + 1, n):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]
    for i in range(n):
        if not math.isfinite(x[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _small_step(dp, p, Tk, tol):
    """True if every parameter step is below tol on its natural scale."""
    Ttot = abs(p[4]) + Tk
    sig = math.sqrt(0.5 * Ttot)
    return (
        abs(dp[0]) <= tol * sig
        and abs(dp[1]) <= tol * sig
        and abs(dp[2]) <= tol
        and abs(dp[3]) <= tol
        and abs(dp[4]) <= tol * Ttot
        and abs(dp[5]) <= tol * abs(p[5])
    )


@njit(cache=True, nogil=True)
def _polish(image, weight, jac, row0, col0, p, Ku, Kuv, Kv, sig_T, Tk, tol, d, mod):
    """Newton steps with the full Hessian, from finite differences of the gradient.

    Gauss-Newton converges only linearly when the residuals are not small (noise, a
    non-Gaussian object), which is too slow for the 1e-9 parameter tolerance; the full
    Hessian ``-db/dp`` includes the residual-curvature term and converges
    quadratically near the optimum. Returns False (p unchanged) if it does not settle.
    """
    H = np.empty((NPAR, NPAR))
    Hn = np.empty((NPAR, NPAR))
    b = np.empty(NPAR)
    bk = np.empty(NPAR)
    dp = np.empty(NPAR)
    q = p.copy()
    pk = p.copy()
    Ttot = abs(p[4]) + Tk
    scale = np.array([math.sqrt(0.5 * Ttot), math.sqrt(0.5 * Ttot), 1.0, 1.0, Ttot,
                      abs(p[5])])
    for _ in range(POLISH_ITER):
        _linearize(image, weight, jac, row0, col0, q, Ku, Kuv, Kv, sig_T, H, b, d, mod, False)
        for k in range(NPAR):
            eps = FD_STEP * scale[k]
            pk[:] = q
            pk[k] += eps
            if not _valid(pk, Ku, Kuv, Kv, d)[3]:
                return False
            _linearize(image, weight, jac, row0, col0, pk, Ku, Kuv, Kv, sig_T, H, bk, d, mod,
                       False)
            for i in range(NPAR):
                Hn[i, k] = -(bk[i] - b[i]) / eps
        for i in range(NPAR):
            for j in range(i):
                Hn[i, j] = Hn[j, i] = 0.5 * (Hn[i, j] + Hn[j, i])
        if not _solve(Hn, b, dp) or np.dot(b, dp) < 0.0:  # not a descent direction
            return False
        q += dp
        if not _valid(q, Ku, Kuv, Kv, d)[3]:
            return False
        if _small_step(dp, q, Tk, tol):
            p[:] = q
            return True
    return False


@njit(cache=True, nogil=True)
def _initial(image, weight, jac, row0, col0, Ku, Kuv, Kv, p):
    """Starting point from adaptive moments (galaxy cov = am cov - kernel, clipped)."""
    detj = abs(jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0])
    Tk = Ku + Kv
    am = np.empty(1, RESULT_DTYPE)[0]
    for key in literal_unroll(VALUE_KEYS):
        am[key] = np.nan
    aflag = admom_one(image, weight, jac, row0, col0, Tk + 8.0 * detj, 5.0 * math.sqrt(detj),
                      AdmomConfig(200, 1e-6, True), am)
    p[:] = 0.0
    if aflag != 0:
        p[4] = Tk if Tk > 0.0 else 8.0 * detj
        return 0.0
    dr = am.row - row0
    dc = am.col - col0
    p[0] = jac[0, 0] * dr + jac[0, 1] * dc
    p[1] = jac[1, 0] * dr + jac[1, 1] * dc
    Cuu = am.Icc - Ku
    Cuv = am.Irc - Kuv
    Cvv = am.Irr - Kv
    T = Cuu + Cvv
    T_am = am.T
    if T > 0.0 and Cuu * Cvv - Cuv * Cuv > 0.0:
        e1 = (Cuu - Cvv) / T
        e2 = 2.0 * Cuv / T
    else:
        # object not larger than the kernel in some direction: keep the am shape
        T = max(T, 0.1 * (Tk if Tk > 0.0 else T_am))
        e1 = am.e1
        e2 = am.e2
    emag = math.sqrt(e1 * e1 + e2 * e2)
    if emag > 0.0:
        gmag = min(emag / (1.0 + math.sqrt(max(1.0 - emag * emag, 0.0))), 0.9)
        p[2] = e1 / emag * gmag
        p[3] = e2 / emag * gmag
    p[4] = T
    return T_am


class KernelMoments(NamedTuple):
    """World covariance of the per-object Gaussian kernel (arcsec^2), each (N,).

    Attributes
    ----------
    Irr, Irc, Icc : float64 (N,)
        ``<v v>``, ``<u v>``, ``<u u>`` (zeros: an unconvolved Gaussian).
    """

    Irr: np.ndarray
    Irc: np.ndarray
    Icc: np.ndarray


class GaussConfig(NamedTuple):
    """Iteration controls of the Gaussian fit (see :func:`mcalflow.measure.gauss.fit_gauss`).

    Attributes
    ----------
    maxiter : int
        Maximum Levenberg-Marquardt iterations (MAXIT beyond).
    tol : float
        Convergence tolerance on the parameter steps.
    """

    maxiter: int
    tol: float


@njit(cache=True, nogil=True)
def gauss_one(image, weight, jac, row0, col0, Ku, Kuv, Kv, guess, conf, res):
    """Fit one object with kernel covariance ``(Ku, Kuv, Kv) = (Icc, Irc, Irr)``.

    ``guess`` is ``(row, col, g1, g2, T, flux)`` (a NaN row: start from adaptive
    moments) and ``conf`` a :class:`GaussConfig`. Fills the record ``res``
    (:data:`~mcalflow.measure.result.RESULT_DTYPE`) and returns its flags.
    """
    maxiter, tol = conf
    res.row = row0
    res.col = col0
    if not any_good(weight):
        return finalize(F.NO_GOOD_PIXELS, res, F.FIT_FAILED)
    if not (Ku >= 0.0 and Kv >= 0.0 and Ku * Kv - Kuv * Kuv >= 0.0):
        return finalize(F.FIT_FAILED, res, F.FIT_FAILED)
    Tk = Ku + Kv
    d = np.empty((3, 3))
    p = np.zeros(NPAR)
    T_am = 0.0
    if math.isfinite(guess[0]):
        dr = guess[0] - row0
        dc = guess[1] - col0
        p[0] = jac[0, 0] * dr + jac[0, 1] * dc
        p[1] = jac[1, 0] * dr + jac[1, 1] * dc
        p[2:5] = guess[2:5]
        p[5] = guess[5]
    else:
        T_am = _initial(image, weight, jac, row0, col0, Ku, Kuv, Kv, p)
    Tuu, Tuv, Tvv, ok = _valid(p, Ku, Kuv, Kv, d)
    if not ok:
        return finalize(F.FIT_FAILED, res, F.FIT_FAILED)
    dr, dc = world_to_pixel(jac, p[0], p[1])
    if not math.isfinite(guess[0]) or not guess[5] > 0.0:
        p[5] = flux_s2n_one(image, weight, jac, row0 + dr, col0 + dc, Tuu, Tuv, Tvv)[0]
    if not p[5] > 0.0:
        return finalize(F.NONPOS_FLUX, res, F.FIT_FAILED)
    T_scale = Tk if Tk > 0.0 else max(T_am, abs(p[4]))
    sig_T = T_FLOOR_FRAC * T_scale

    ny, nx = image.shape
    const = 0.0  # sum w I^2, so that chi2 = const + S + prior
    for r in range(ny):
        for c in range(nx):
            if weight[r, c] > 0.0:
                const += weight[r, c] * image[r, c] * image[r, c]
    H = np.zeros((NPAR, NPAR))
    b = np.zeros(NPAR)
    A = np.zeros((NPAR, NPAR))
    dp = np.zeros(NPAR)
    trial = np.zeros(NPAR)
    mod = np.zeros((ny, nx))
    lam = LAMBDA0
    polish_at = POLISH_START
    flag = F.MAXIT
    for _ in range(maxiter):
        chi2 = const + _prior(p, sig_T) + _linearize(
            image, weight, jac, row0, col0, p, Ku, Kuv, Kv, sig_T, H, b, d, mod)
        # convergence test on the undamped Gauss-Newton step: its size, or a predicted
        # chi2 decrease (b.dp / 2) too small to mean anything statistically
        if _solve(H, b, dp):
            pred = 0.5 * np.dot(b, dp)
            if _small_step(dp, p, Tk, tol):
                trial[:] = p + dp
                if _valid(trial, Ku, Kuv, Kv, d)[3]:
                    p[:] = trial
                flag = 0
                break
            # close to the optimum (pred in chi2 units): finish with Newton steps
            resolved = pred <= CHI2_RESOLUTION * max(chi2, 1.0)
            if pred <= polish_at or resolved:
                trial[:] = p
                if _polish(image, weight, jac, row0, col0, trial, Ku, Kuv, Kv, sig_T, Tk, tol,
                           d, mod):
                    p[:] = trial
                    flag = 0
                    break
                if resolved:
                    flag = 0  # polish failed but the GN point is statistically converged
                    break
                polish_at *= 1e-5  # retry only much closer
                chi2 = const + _prior(p, sig_T) + _linearize(
                    image, weight, jac, row0, col0, p, Ku, Kuv, Kv, sig_T, H, b, d, mod)
        accepted = False
        while lam < LAMBDA_MAX:
            A[:, :] = H
            for i in range(NPAR):
                A[i, i] += lam * max(H[i, i], 1e-12)
            if _solve(A, b, dp):
                trial[:] = p + dp
                dchi2 = _delta_chi2(image, weight, jac, row0, col0, trial, Ku, Kuv, Kv, sig_T,
                                    p, d, mod)
                if dchi2 <= 0.0:
                    accepted = True
                    lam = max(0.1 * lam, 1e-10)
                    p[:] = trial
                    break
            lam *= 10.0
        if not accepted:
            flag = F.FIT_FAILED
            break

    dr, dc = world_to_pixel(jac, p[0], p[1])
    res.row = row0 + dr
    res.col = col0 + dc
    if flag == 0:
        if not p[4] > 0.0:
            flag = F.NONPOS_SIZE
        if not p[5] > 0.0:
            flag |= F.NONPOS_FLUX
    if flag == 0:
        Cuu, Cuv, Cvv = _cov(p[2], p[3], p[4], d)
        res.e1 = p[2]
        res.e2 = p[3]
        res.T = p[4]
        res.Irr = Cvv
        res.Irc = Cuv
        res.Icc = Cuu
        flux, s2n = flux_s2n_one(image, weight, jac, res.row, res.col,
                                 Cuu + Ku, Cuv + Kuv, Cvv + Kv)
        res.flux = flux
        res.s2n = s2n
    return finalize(flag, res, F.FIT_FAILED)


@njit(cache=True, nogil=True)
def gauss_batch(stamps, kernel, guess, conf, res):
    """Run :func:`gauss_one` on every object of ``stamps`` (a
    :class:`~mcalflow.measure.result.Stamps`) with its :class:`KernelMoments` and
    ``guess[i]`` (N, 6); fills the records ``res`` (N,) in place."""
    image, weight, jac, row0, col0 = stamps
    for i in range(image.shape[0]):
        gauss_one(image[i], weight[i], jac[i], row0[i], col0[i], kernel.Icc[i], kernel.Irc[i],
                  kernel.Irr[i], guess[i], conf, res[i])
