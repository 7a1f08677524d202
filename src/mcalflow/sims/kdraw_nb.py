"""Numba kernel of the k-space renderer: one object's folded Fourier image.

The continuous profile ``H(k) = PSF(k) pixel(k) sum_c f_c(k)`` is evaluated on the
lattice ``k_m = 2 pi m / (N s)`` out to ``|k| < kmax`` (about twice the Nyquist
frequency, where the PSF has died) and folded onto the ``N x N`` periodic lattice,
which is exactly what sampling the image at pixel centres does to modes beyond Nyquist.
Only the half plane ``m_x >= 0`` is evaluated (the image is real); modes with ``m_x``
past ``N / 2`` reach the stored half through their Hermitian partners.
"""

from __future__ import annotations

import numba
import numpy as np

#: component kinds of the ``comps`` rows
EXP, DEV, POINT = 0, 1, 2


@numba.njit(cache=True, inline="always")
def _dev_ft(q: float, table: np.ndarray, dq: float, tail: float) -> float:
    """De Vaucouleurs FT at ``q = k * hlr`` (unit flux): 4-point Lagrange in the table,
    the ``q^-2.25`` asymptote beyond it (where the PSF leaves nothing)."""
    u = q / dq
    i = int(u)
    n = table.shape[0]
    if i >= n - 3:
        qmax = (n - 3) * dq
        return tail * (qmax / q) ** 2.25
    if i < 1:
        i = 1
    t = u - i
    # Lagrange weights on nodes i-1, i, i+1, i+2 at offset t from node i
    w0 = -t * (t - 1.0) * (t - 2.0) / 6.0
    w1 = (t + 1.0) * (t - 1.0) * (t - 2.0) / 2.0
    w2 = -(t + 1.0) * t * (t - 2.0) / 2.0
    w3 = (t + 1.0) * t * (t - 1.0) / 6.0
    return w0 * table[i - 1] + w1 * table[i] + w2 * table[i + 1] + w3 * table[i + 2]


@numba.njit(cache=True)
def _phases(k0: float, dk: float, count: int, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``exp(-i (k0 + m dk) x_j)`` for ``m < count`` by recurrence in ``m`` (two
    exponentials per point instead of ``count``; rounding grows ~ ``count`` ulp)."""
    n = pos.shape[0]
    re = np.empty((count, n))
    im = np.empty((count, n))
    for j in range(n):
        z = np.exp(-1j * k0 * pos[j])
        step = np.exp(-1j * dk * pos[j])
        for m in range(count):
            re[m, j] = z.real
            im[m, j] = z.imag
            z *= step
    return re, im


@numba.njit(cache=True, fastmath=True)
def _knot_sum(xr: np.ndarray, xi: np.ndarray, yr: np.ndarray, yi: np.ndarray) -> complex:
    """``sum_j (yr + i yi)_j (xr + i xi)_j`` (separate real arrays: this vectorises)."""
    sr = 0.0
    si = 0.0
    for j in range(xr.shape[0]):
        sr += xr[j] * yr[j] - xi[j] * yi[j]
        si += xr[j] * yi[j] + xi[j] * yr[j]
    return complex(sr, si)


@numba.njit(cache=True, fastmath=True)
def fold_kimage(psfk: np.ndarray, kx: np.ndarray, ky: np.ndarray, phx: np.ndarray,
                phy: np.ndarray, comps: np.ndarray, knot_xy: np.ndarray, knot_w: float,
                table: np.ndarray, dq: float, kmax2: float, out: np.ndarray) -> None:
    """Accumulate one object's folded half-plane Fourier image into ``out``.

    Parameters
    ----------
    psfk : ndarray (2N-1, N) float64
        PSF x pixel transform at ``(ky[i], kx[j])``; zero outside the ``kmax`` disk.
    kx : ndarray (N,) float64
        ``2 pi m_x / (N s)`` for ``m_x = 0 .. N-1`` [rad / arcsec].
    ky : ndarray (2N-1,) float64
        The same for ``m_y = -(N-1) .. N-1``.
    phx, phy : ndarray complex128
        ``exp(-i k x0)`` per axis: the profile centre ``x0`` relative to pixel 0.
    comps : ndarray (nc, 5) float64
        ``flux, kind, qxx, qxy, qyy``: ``q^2 = qxx kx^2 + 2 qxy kx ky + qyy ky^2`` is the
        squared FT argument in units of the component's scale (``r0`` for EXP, the
        half-light radius for DEV; POINT ignores it).
    knot_xy : ndarray (nk, 2) float64
        Point sources of flux ``knot_w`` each (``nk = 0``: none); their transform
        ``w sum_j exp(-i k y_j)`` is separable in ``kx, ky``.
    knot_w : float
    table, dq : the de Vaucouleurs FT tabulated at ``q = i dq``.
    kmax2 : float
        Modes with ``|k|^2 >= kmax2`` are left out (what they hold is below tolerance).
    out : ndarray (N, N // 2 + 1) complex128
        Folded Fourier image, added to (``numpy.fft.irfft2`` layout).
    """
    n = kx.shape[0]
    half = n // 2
    tail = table[table.shape[0] - 3]
    nc = comps.shape[0]
    nk = knot_xy.shape[0]
    dk = kx[1] - kx[0]
    xr, xi = _phases(0.0, dk, n, knot_xy[:, 0].copy())
    yr, yi = _phases(ky[0], dk, ky.shape[0], knot_xy[:, 1].copy())
    for iy in range(ky.shape[0]):
        my = iy - (n - 1)
        ty = my % n
        tyc = (-my) % n
        kyv = ky[iy]
        if kyv * kyv >= kmax2:
            continue
        for ix in range(n):
            kxv = kx[ix]
            if kxv * kxv + kyv * kyv >= kmax2:
                break
            p = psfk[iy, ix]
            s = 0.0
            for c in range(nc):
                flux = comps[c, 0]
                kind = int(comps[c, 1])
                if kind == POINT:
                    s += flux
                    continue
                q2 = comps[c, 2] * kxv * kxv + 2.0 * comps[c, 3] * kxv * kyv \
                    + comps[c, 4] * kyv * kyv
                if kind == EXP:
                    a = 1.0 + q2
                    s += flux / (a * np.sqrt(a))
                else:
                    s += flux * _dev_ft(np.sqrt(q2), table, dq, tail)
            v = complex(s)
            if nk > 0:
                v += knot_w * _knot_sum(xr[ix], xi[ix], yr[iy], yi[iy])
            v *= p * phx[ix] * phy[iy]
            if ix <= half:
                out[ty, ix] += v
            if ix >= half:
                out[tyc, n - ix] += v.conjugate()
