"""Numba kernels of the Fourier engine: k-space gathers and the metacal spectra.

The arithmetic over plain arrays lives here; :mod:`engine_fourier` validates inputs,
builds the grids and explains the method. Grids are stored "extended": the full
(Hermitian-completed) k plane of each padded transform, repeated periodically over a
margin, so a gather is a plain ``w x w`` window with no wrapping or branches.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _weights(t, coeffs, out):
    """Kernel weights of the ``w`` grid nodes around grid coordinate ``t``.

    Returns the index of the first node; ``out[l]`` is the weight of node ``i0 + l``.
    Each tap's weight is a polynomial (Horner, ``coeffs[l]`` highest power first) in
    the centred fractional offset, which is much cheaper than ``exp(sqrt(.))``.
    """
    w = coeffs.shape[0]
    deg = coeffs.shape[1]
    i0 = int(np.ceil(t - 0.5 * w))
    x = t - i0 - 0.5 * w + 0.5  # in (-1/2, 1/2]
    for tap in range(w):
        v = coeffs[tap, 0]
        for d in range(1, deg):
            v = v * x + coeffs[tap, d]
        out[tap] = v
    return i0


@nb.njit(cache=True, inline="always")
def _uhat(k, table, dk):
    """Tabulated 1-d Fourier transform of the x interpolant at ``|k|`` (linear interp)."""
    u = abs(k) / dk
    j = int(u)
    if j >= table.shape[0] - 1:
        return 0.0
    f = u - j
    return table[j] * (1.0 - f) + table[j + 1] * f


@nb.njit(cache=True, inline="always")
def _put(out, i, t, row, mrow, ix, nout, nyq_sum, z):
    """Add one drawn k value to the rfft2 half plane, wrapping beyond Nyquist."""
    nyq = nout // 2
    if ix < nyq:
        out[i, t, row, ix] += z
    elif ix == nyq:
        out[i, t, row, ix] += z
        if nyq_sum:
            out[i, t, mrow, ix] += z.conjugate()
    else:
        out[i, t, mrow, nout - ix] += z.conjugate()


@nb.njit(cache=True)
def metacal_spectra(
    ext_img, ext_psf, ext_noise, ext_rot, off, dgrid, coeffs,
    set_mt, set_img_out, set_noise_out, rot_t, ph_img_x, ph_img_y, ph_n_x, ph_n_y,
    kern, jinv_t, maxk2, uhat_table, uhat_dk, use_uhat, nout, half, nyq_sum, out, bad,
):
    """Metacal spectra of every object and type on the output half plane.

    Parameters
    ----------
    ext_img, ext_psf, ext_noise : complex (N, E, E)
        Extended k grids (deapodised image, PSF, noise); ``ext_noise`` may have N = 0.
    ext_rot : complex (N, E, E)
        The PSF grid rotated onto itself (``E[Q^T m]``) when every ``Q`` is a lattice
        rotation; then the rotated PSF shares the taps and weights of the other
        grids (N = 0 otherwise, and ``B(Q^T q)`` is a second gather).
    off : int
        Extended index of k = 0.
    dgrid : float
        Grid spacing 2 pi / Np of the padded transforms (rad / pixel).
    coeffs : float (w, deg)
        Polynomial coefficients of the interpolation kernel.
    set_mt : float (N, S, 2, 2)
        Pixel-frame ``M^T`` of each point set: the set is ``q = M^T k``.
    set_img_out, set_noise_out : int (S,)
        Output type of the image path / noise path evaluated on each set (-1: none).
    rot_t : float (N, 2, 2)
        Pixel-frame ``Q^T`` of the rotated PSF of the noise path: ``B_rot(q) = B(Q^T q)``.
    ph_img_x, ph_img_y, ph_n_x, ph_n_y : complex (N, S, nx_k) / (N, S, ny_k)
        Separable phases (centring of image, PSF and output) of the two paths.
    kern : complex (N, 2 H + 1, H + 1)
        Reconvolution kernel on the drawn half plane, rows ky = -H..H grid steps, with
        ``H = max(half)``; so are the phases.
    jinv_t : float (N, 2, 2)
        ``J^-T``: pixel-frame k to sky-frame k (for the PSF maxk cut).
    maxk2 : float (N,)
        Squared sky-frame maxk of the PSF; the deconvolution is zero beyond it.
    uhat_table, uhat_dk, use_uhat :
        x-interpolant transform; ``use_uhat`` when the rotated PSF is off the pixel
        lattice so that the interpolant's transform does not cancel in the noise path.
    nout : int
        Output FFT size.
    half : int (N,)
        Drawn k range of each object in output grid steps (``nout // 2`` unless its maxk
        exceeds the Nyquist frequency); the drawn plane is wrapped onto the output grid
        as GalSim does (k-space aliasing = exact sampling in real space).
    nyq_sum : bool
        Add the mirrored kx = -pi term to the Nyquist column (aliasing) instead of
        leaving the half-plane value alone.
    out : complex (N, ntypes, nout, nout // 2 + 1)
        Accumulated spectra in FFT row order (rfft2 layout); must be zero on entry.
    bad : bool (N,)
        Set where a deconvolution hit a zero PSF transform.
    """
    n = ext_img.shape[0]
    nsets = set_mt.shape[1]
    w = coeffs.shape[0]
    has_noise = ext_noise.shape[0] > 0
    fused = ext_rot.shape[0] > 0
    hmax = kern.shape[2] - 1
    wx = np.empty(w)
    wy = np.empty(w)
    vx = np.empty(w)
    vy = np.empty(w)
    dk_out = 2.0 * np.pi / nout
    inv_d = 1.0 / dgrid
    # axis-aligned sets (q_x from kx only, q_y from ky only): weights tabulated per
    # column and row instead of per point
    tab_x = np.empty((hmax + 1, w))
    tab_y = np.empty((2 * hmax + 1, w))
    tab_x0 = np.empty(hmax + 1, np.int64)
    tab_y0 = np.empty(2 * hmax + 1, np.int64)
    for i in range(n):
        gi = ext_img[i]
        gp = ext_psf[i]
        kmax2 = maxk2[i]
        ja, jb, jc, jd = jinv_t[i, 0, 0], jinv_t[i, 0, 1], jinv_t[i, 1, 0], jinv_t[i, 1, 1]
        ra, rb, rc, rd = rot_t[i, 0, 0], rot_t[i, 0, 1], rot_t[i, 1, 0], rot_t[i, 1, 1]
        for s in range(nsets):
            ti = set_img_out[s]
            tn = set_noise_out[s] if has_noise else -1
            if ti < 0 and tn < 0:
                continue
            ma, mb = set_mt[i, s, 0, 0], set_mt[i, s, 0, 1]
            mc, md = set_mt[i, s, 1, 0], set_mt[i, s, 1, 1]
            separable = mb == 0.0 and mc == 0.0
            if separable:
                for ix in range(hmax + 1):
                    tab_x0[ix] = _weights(ma * ix * dk_out * inv_d, coeffs, wx) + off
                    tab_x[ix] = wx
                for iy in range(2 * hmax + 1):
                    tab_y0[iy] = _weights(md * (iy - hmax) * dk_out * inv_d, coeffs, wy) + off
                    tab_y[iy] = wy
            h = half[i]
            for iy in range(hmax - h, hmax + h + 1):
                jy = iy - hmax
                ky = jy * dk_out
                # wrapped target of (kx, ky) and of its Hermitian mirror: rows -pi and +pi
                # both land on the Nyquist row (summed, as GalSim wraps)
                row = jy % nout
                mrow = (-jy) % nout
                for ix in range(h + 1):
                    kx = ix * dk_out
                    qx = ma * kx + mb * ky
                    qy = mc * kx + md * ky
                    ux = ja * qx + jb * qy
                    uy = jc * qx + jd * qy
                    if ux * ux + uy * uy > kmax2:
                        continue
                    g = kern[i, iy, ix]
                    if separable:
                        x0 = tab_x0[ix]
                        y0 = tab_y0[iy]
                        for c in range(w):
                            wx[c] = tab_x[ix, c]
                            wy[c] = tab_y[iy, c]
                    else:
                        x0 = _weights(qx * inv_d, coeffs, wx) + off
                        y0 = _weights(qy * inv_d, coeffs, wy) + off
                    a_re = 0.0
                    a_im = 0.0
                    b_re = 0.0
                    b_im = 0.0
                    c_re = 0.0
                    c_im = 0.0
                    e_re = 0.0
                    e_im = 0.0
                    for r in range(w):
                        sa_re = 0.0
                        sa_im = 0.0
                        sb_re = 0.0
                        sb_im = 0.0
                        sc_re = 0.0
                        sc_im = 0.0
                        se_re = 0.0
                        se_im = 0.0
                        for c in range(w):
                            wc = wx[c]
                            va = gi[y0 + r, x0 + c]
                            vb = gp[y0 + r, x0 + c]
                            sa_re += wc * va.real
                            sa_im += wc * va.imag
                            sb_re += wc * vb.real
                            sb_im += wc * vb.imag
                            if tn >= 0:
                                vc = ext_noise[i, y0 + r, x0 + c]
                                sc_re += wc * vc.real
                                sc_im += wc * vc.imag
                                if fused:
                                    ve = ext_rot[i, y0 + r, x0 + c]
                                    se_re += wc * ve.real
                                    se_im += wc * ve.imag
                        wr = wy[r]
                        e_re += wr * se_re
                        e_im += wr * se_im
                        a_re += wr * sa_re
                        a_im += wr * sa_im
                        b_re += wr * sb_re
                        b_im += wr * sb_im
                        c_re += wr * sc_re
                        c_im += wr * sc_im
                    if ti >= 0:
                        den = b_re * b_re + b_im * b_im
                        if den == 0.0:
                            bad[i] = True
                        else:
                            z = complex(a_re * b_re + a_im * b_im, a_im * b_re - a_re * b_im) / den
                            _put(out, i, ti, row, mrow, ix, nout, nyq_sum,
                                 z * g * ph_img_x[i, s, ix] * ph_img_y[i, s, iy])
                    if tn >= 0:
                        px = ra * qx + rb * qy
                        py = rc * qx + rd * qy
                    if tn >= 0 and not fused:
                        # rotated PSF off the lattice: B(Q^T q), a second gather
                        x1 = _weights(px * inv_d, coeffs, vx) + off
                        y1 = _weights(py * inv_d, coeffs, vy) + off
                        for r in range(w):
                            se_re = 0.0
                            se_im = 0.0
                            for c in range(w):
                                ve = gp[y1 + r, x1 + c]
                                se_re += vx[c] * ve.real
                                se_im += vx[c] * ve.imag
                            e_re += vy[r] * se_re
                            e_im += vy[r] * se_im
                    if tn >= 0:
                        den = e_re * e_re + e_im * e_im
                        if den == 0.0:
                            bad[i] = True
                            continue
                        z = complex(c_re * e_re + c_im * e_im, c_im * e_re - c_re * e_im) / den
                        if use_uhat:
                            num = _uhat(qx, uhat_table, uhat_dk) * _uhat(qy, uhat_table, uhat_dk)
                            dd = _uhat(px, uhat_table, uhat_dk) * _uhat(py, uhat_table, uhat_dk)
                            if dd == 0.0:
                                bad[i] = True
                                continue
                            z *= num / dd
                        _put(out, i, tn, row, mrow, ix, nout, nyq_sum,
                             z * g * ph_n_x[i, s, ix] * ph_n_y[i, s, iy])


@nb.njit(cache=True)
def extend_grids(half, npad, off, out):
    """Full, periodically extended k planes from rfft2 half planes.

    ``out[i, e_y, e_x]`` is the transform at ``m = (e_x - off, e_y - off)``; the
    negative-kx half comes from Hermitian symmetry.
    """
    n = half.shape[0]
    size = 2 * off + 1
    nh = npad // 2
    for i in range(n):
        for ey in range(size):
            my = (ey - off) % npad
            mmy = (-(ey - off)) % npad
            for ex in range(size):
                mx = (ex - off) % npad
                if mx <= nh:
                    out[i, ey, ex] = half[i, my, mx]
                else:
                    out[i, ey, ex] = half[i, mmy, npad - mx].conjugate()


@nb.njit(cache=True)
def rotate_grids(ext, rot_t, off, out):
    """``out[i][m] = ext[i][Q^T m]`` for lattice rotations ``Q^T`` (integer matrices)."""
    n = ext.shape[0]
    size = ext.shape[1]
    for i in range(n):
        a = int(np.round(rot_t[i, 0, 0]))
        b = int(np.round(rot_t[i, 0, 1]))
        c = int(np.round(rot_t[i, 1, 0]))
        d = int(np.round(rot_t[i, 1, 1]))
        for ey in range(size):
            my = ey - off
            for ex in range(size):
                mx = ex - off
                out[i, c * mx + d * my + off, a * mx + b * my + off] = ext[i, ey, ex]
