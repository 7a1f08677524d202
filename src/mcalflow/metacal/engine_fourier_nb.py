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
    Each tap's weight is a polynomial in the centred fractional offset,
    ``coeffs[d, l]`` (highest power first), evaluated by Horner for all taps at
    once: much cheaper than ``exp(sqrt(.))`` and vectorisable over taps.
    """
    deg = coeffs.shape[0]
    w = coeffs.shape[1]
    i0 = int(np.ceil(t - 0.5 * w))
    x = t - i0 - 0.5 * w + 0.5  # in (-1/2, 1/2]
    for tap in range(w):
        out[tap] = coeffs[0, tap]
    for d in range(1, deg):
        for tap in range(w):
            out[tap] = out[tap] * x + coeffs[d, tap]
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


@nb.njit(cache=True, inline="always")
def _gather2(g, y0, x0, wx, wy, off):
    """``sum_{r,c} wy[r] wx[c] g[y0 + r, x0 + c, off:off + 4]``: two complex channels.

    ``g`` is the float view of one grid (re, im of each channel adjacent): each tap is
    one broadcast weight times 4 contiguous doubles.
    """
    w = wx.shape[0]
    a0 = a1 = a2 = a3 = 0.0
    for r in range(w):
        s0 = s1 = s2 = s3 = 0.0
        yy = y0 + r
        for c in range(w):
            wc = wx[c]
            xx = x0 + c
            s0 += wc * g[yy, xx, off]
            s1 += wc * g[yy, xx, off + 1]
            s2 += wc * g[yy, xx, off + 2]
            s3 += wc * g[yy, xx, off + 3]
        wr = wy[r]
        a0 += wr * s0
        a1 += wr * s1
        a2 += wr * s2
        a3 += wr * s3
    return complex(a0, a1), complex(a2, a3)


@nb.njit(cache=True, inline="always")
def _row_weights(m0, m1, ky, h, dk_out, inv_d, coeffs, off, i0, frac, wt):
    """Kernel weights along one output row for the coordinate ``q = m0 kx + m1 ky``.

    ``i0[ix]`` is the first grid node (plus ``off``) and ``wt[tap, ix]`` the weight of
    node ``i0 + tap`` at ``kx = ix dk_out``: the same Horner polynomials as
    :func:`_weights`, evaluated with the row's points innermost so that they vectorise.
    """
    deg = coeffs.shape[0]
    w = coeffs.shape[1]
    for ix in range(h + 1):
        t = (m0 * (ix * dk_out) + m1 * ky) * inv_d
        j = np.ceil(t - 0.5 * w)
        frac[ix] = t - j - 0.5 * w + 0.5
        i0[ix] = int(j) + off
    for tap in range(w):
        c0 = coeffs[0, tap]
        for ix in range(h + 1):
            wt[tap, ix] = c0
        for d in range(1, deg):
            cd = coeffs[d, tap]
            for ix in range(h + 1):
                wt[tap, ix] = wt[tap, ix] * frac[ix] + cd


@nb.njit(cache=True, inline="always")
def _gather2t(g, y0, x0, wxt, wyt, ix, off):
    """:func:`_gather2` with the weights of point ``ix`` from row tables ``w[tap, ix]``."""
    w = wxt.shape[0]
    a0 = a1 = a2 = a3 = 0.0
    for r in range(w):
        s0 = s1 = s2 = s3 = 0.0
        yy = y0 + r
        for c in range(w):
            wc = wxt[c, ix]
            xx = x0 + c
            s0 += wc * g[yy, xx, off]
            s1 += wc * g[yy, xx, off + 1]
            s2 += wc * g[yy, xx, off + 2]
            s3 += wc * g[yy, xx, off + 3]
        wr = wyt[r, ix]
        a0 += wr * s0
        a1 += wr * s1
        a2 += wr * s2
        a3 += wr * s3
    return complex(a0, a1), complex(a2, a3)


@nb.njit(cache=True, inline="always")
def _two_pass(grid, s, off, h, hmax, tab_x, tab_y, tab_x0, tab_y0, xrows, sep):
    """Two complex channels (floats ``off:off + 4``) of an axis-aligned set, in two passes.

    The ``w x w`` gather factorises: interpolate in kx on every grid row the set
    reaches, then in ky (a long contiguous sum). Same sums, same order, ~3x fewer
    operations than per-point gathers. ``sep[s, iy, ix, :]`` receives the 4 floats.
    """
    w = tab_x.shape[2]
    ylo = tab_y0[s, hmax - h]
    yhi = ylo
    for iy in range(hmax - h, hmax + h + 1):
        ylo = min(ylo, tab_y0[s, iy])
        yhi = max(yhi, tab_y0[s, iy])
    for yy in range(ylo, yhi + w):
        for ix in range(h + 1):
            x0 = tab_x0[s, ix]
            s0 = s1 = s2 = s3 = 0.0
            for c in range(w):
                wc = tab_x[s, ix, c]
                s0 += wc * grid[yy, x0 + c, off]
                s1 += wc * grid[yy, x0 + c, off + 1]
                s2 += wc * grid[yy, x0 + c, off + 2]
                s3 += wc * grid[yy, x0 + c, off + 3]
            xrows[yy, ix, 0] = s0
            xrows[yy, ix, 1] = s1
            xrows[yy, ix, 2] = s2
            xrows[yy, ix, 3] = s3
    for iy in range(hmax - h, hmax + h + 1):
        y0 = tab_y0[s, iy]
        for ix in range(h + 1):
            for ch in range(4):
                sep[s, iy, ix, ch] = 0.0
        for r in range(w):
            wr = tab_y[s, iy, r]
            yr = y0 + r
            for ix in range(h + 1):
                for ch in range(4):
                    sep[s, iy, ix, ch] += wr * xrows[yr, ix, ch]


# reassociation and contraction (FMA) let LLVM vectorise the tap sums; no nnan/ninf,
# so a vanishing PSF transform is still detected
_FAST = {"contract", "reassoc", "nsz", "arcp"}
# error_model="numpy": no ZeroDivisionError branches (every divisor is tested first)


@nb.njit(cache=True, fastmath=_FAST, error_model="numpy")
def metacal_spectra(
    ext, has_noise, fused, oy, ox, dgrid, coeffs,
    set_mt, set_img_out, set_noise_out, rot_t, ph_img_x, ph_img_y, ph_n_x, ph_n_y,
    kern, jinv_t, maxk2, uhat_table, uhat_dk, use_uhat, nout, half, nyq_sum,
    group, out, bad,
):
    """Metacal spectra of every object and type on the output half plane.

    Two stages per object. The *deconvolution stage* depends only on the PSF, the
    Jacobian and the kernel: at every point of every set it gathers the PSF (and rotated
    PSF) channels and stores ``D = conj(B) / |B|^2 * K`` for the image and noise paths
    (zero beyond the PSF's maxk). The *object stage* gathers the image and noise
    channels and adds ``A D`` times the centring phases. Objects of one ``group`` (same
    PSF bytes, Jacobian and kernel, found by the caller) share the deconvolution
    stage, which is computed once per group: bitwise the same as recomputing it, so an
    object's output does not depend on the other objects of its batch.

    Parameters
    ----------
    ext : float (N, Ey, Ex, 8)
        Float view of the extended k grids, 4 interleaved complex channels: deapodised
        image, noise, PSF and, when every ``Q`` is a lattice rotation, the PSF rotated
        onto itself (``B[Q^T m]``, sharing the taps and weights of the others;
        otherwise ``B(Q^T q)`` is a second gather of the PSF channel). Channels
        without data are zero.
    has_noise, fused : bool
        Whether channel 1 (noise) and channel 3 (rotated PSF) hold data.
    oy, ox : int
        Extended indices of k = 0.
    dgrid : float
        Grid spacing 2 pi / Np of the padded transforms (rad / pixel).
    coeffs : float (deg, w)
        Polynomial coefficients of the interpolation kernel (highest power first).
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
    group : int (N,)
        Objects with equal ``group`` have identical PSF, Jacobian, kernel and ``half``.
    out : complex (N, ntypes, nout, nout // 2 + 1)
        Accumulated spectra in FFT row order (rfft2 layout); must be zero on entry.
    bad : bool (N,)
        Set where a deconvolution hit a zero PSF transform.
    """
    nsets = set_mt.shape[1]
    w = coeffs.shape[1]
    hmax = kern.shape[2] - 1
    wx = np.empty(w)
    wy = np.empty(w)
    vx = np.empty(w)
    vy = np.empty(w)
    dk_out = 2.0 * np.pi / nout
    inv_d = 1.0 / dgrid
    # axis-aligned sets (q_x from kx only, q_y from ky only): weights tabulated per
    # column and row instead of per point
    tab_x = np.empty((nsets, hmax + 1, w))
    tab_y = np.empty((nsets, 2 * hmax + 1, w))
    tab_x0 = np.empty((nsets, hmax + 1), np.int64)
    tab_y0 = np.empty((nsets, 2 * hmax + 1), np.int64)
    # two-pass interpolation of axis-aligned sets: kx-interpolated grid rows, and the
    # set's values on the drawn half plane (2 interleaved channels)
    xrows = np.empty((ext.shape[1], hmax + 1, 4))
    sep = np.empty((nsets, 2 * hmax + 1, hmax + 1, 4))
    # deconvolution stage of the current group: image and noise paths per set and point
    d_img = np.zeros((nsets, 2 * hmax + 1, hmax + 1), np.complex128)
    d_n = np.zeros((nsets, 2 * hmax + 1, hmax + 1), np.complex128)
    # per-row weights of non-axis-aligned sets, for every set and row: computed by the
    # deconvolution stage of a group, reused by the object stage of its members (the
    # weights depend only on the Jacobian and the drawn range, part of the group key)
    rx0 = np.empty((nsets, 2 * hmax + 1, hmax + 1), np.int64)
    ry0 = np.empty((nsets, 2 * hmax + 1, hmax + 1), np.int64)
    rfrac = np.empty(hmax + 1)
    rwx = np.empty((nsets, 2 * hmax + 1, w, hmax + 1))
    rwy = np.empty((nsets, 2 * hmax + 1, w, hmax + 1))
    order = np.argsort(group, kind="mergesort")
    last = -1
    group_bad = False
    for i in order:
        grid = ext[i]
        h = half[i]
        if group[i] != last:
            last = group[i]
            group_bad = False
            kmax2 = maxk2[i]
            ja, jb, jc, jd = jinv_t[i, 0, 0], jinv_t[i, 0, 1], jinv_t[i, 1, 0], jinv_t[i, 1, 1]
            ra, rb, rc, rd = rot_t[i, 0, 0], rot_t[i, 0, 1], rot_t[i, 1, 0], rot_t[i, 1, 1]
            for s in range(nsets):
                if set_mt[i, s, 0, 1] == 0.0 and set_mt[i, s, 1, 0] == 0.0:
                    ma = set_mt[i, s, 0, 0]
                    md = set_mt[i, s, 1, 1]
                    for ix in range(hmax + 1):
                        tab_x0[s, ix] = _weights(ma * ix * dk_out * inv_d, coeffs, wx) + ox
                        tab_x[s, ix] = wx
                    for iy in range(2 * hmax + 1):
                        tab_y0[s, iy] = _weights(md * (iy - hmax) * dk_out * inv_d, coeffs, wy) + oy
                        tab_y[s, iy] = wy
            for s in range(nsets):
                ti = set_img_out[s]
                tn = set_noise_out[s] if has_noise else -1
                if ti < 0 and tn < 0:
                    continue
                ma, mb = set_mt[i, s, 0, 0], set_mt[i, s, 0, 1]
                mc, md = set_mt[i, s, 1, 0], set_mt[i, s, 1, 1]
                separable = mb == 0.0 and mc == 0.0
                if separable:
                    _two_pass(grid, s, 4, h, hmax, tab_x, tab_y, tab_x0, tab_y0, xrows, sep)
                for iy in range(hmax - h, hmax + h + 1):
                    ky = (iy - hmax) * dk_out
                    if not separable:
                        _row_weights(ma, mb, ky, h, dk_out, inv_d, coeffs, ox, rx0[s, iy],
                                     rfrac, rwx[s, iy])
                        _row_weights(mc, md, ky, h, dk_out, inv_d, coeffs, oy, ry0[s, iy],
                                     rfrac, rwy[s, iy])
                    for ix in range(h + 1):
                        d_img[s, iy, ix] = 0.0
                        d_n[s, iy, ix] = 0.0
                        kx = ix * dk_out
                        qx = ma * kx + mb * ky
                        qy = mc * kx + md * ky
                        ux = ja * qx + jb * qy
                        uy = jc * qx + jd * qy
                        if ux * ux + uy * uy > kmax2:
                            continue
                        g = kern[i, iy, ix]
                        if separable:
                            vb = complex(sep[s, iy, ix, 0], sep[s, iy, ix, 1])
                            ve = complex(sep[s, iy, ix, 2], sep[s, iy, ix, 3])
                        else:
                            vb, ve = _gather2t(grid, ry0[s, iy, ix], rx0[s, iy, ix], rwx[s, iy],
                                               rwy[s, iy], ix, 4)
                        if ti >= 0:
                            den = vb.real * vb.real + vb.imag * vb.imag
                            if den == 0.0:
                                group_bad = True
                            else:
                                d_img[s, iy, ix] = vb.conjugate() * (1.0 / den) * g
                        if tn < 0:
                            continue
                        px = ra * qx + rb * qy
                        py = rc * qx + rd * qy
                        if fused:
                            e = ve
                        else:
                            # rotated PSF off the lattice: B(Q^T q), a second gather
                            x1 = _weights(px * inv_d, coeffs, vx) + ox
                            y1 = _weights(py * inv_d, coeffs, vy) + oy
                            e_re = 0.0
                            e_im = 0.0
                            for r in range(w):
                                se_re = 0.0
                                se_im = 0.0
                                for c in range(w):
                                    se_re += vx[c] * grid[y1 + r, x1 + c, 4]
                                    se_im += vx[c] * grid[y1 + r, x1 + c, 5]
                                e_re += vy[r] * se_re
                                e_im += vy[r] * se_im
                            e = complex(e_re, e_im)
                        den = e.real * e.real + e.imag * e.imag
                        if den == 0.0:
                            group_bad = True
                            continue
                        z = e.conjugate() * (1.0 / den) * g
                        if use_uhat:
                            num = _uhat(qx, uhat_table, uhat_dk) * _uhat(qy, uhat_table, uhat_dk)
                            dd = _uhat(px, uhat_table, uhat_dk) * _uhat(py, uhat_table, uhat_dk)
                            if dd == 0.0:
                                group_bad = True
                                continue
                            z *= num / dd
                        d_n[s, iy, ix] = z
        if group_bad:
            bad[i] = True
        # object stage
        for s in range(nsets):
            ti = set_img_out[s]
            tn = set_noise_out[s] if has_noise else -1
            if ti < 0 and tn < 0:
                continue
            ma, mb = set_mt[i, s, 0, 0], set_mt[i, s, 0, 1]
            mc, md = set_mt[i, s, 1, 0], set_mt[i, s, 1, 1]
            separable = mb == 0.0 and mc == 0.0
            if separable:
                _two_pass(grid, s, 0, h, hmax, tab_x, tab_y, tab_x0, tab_y0, xrows, sep)
            for iy in range(hmax - h, hmax + h + 1):
                jy = iy - hmax
                ky = jy * dk_out
                # wrapped target of (kx, ky) and of its Hermitian mirror: rows -pi and +pi
                # both land on the Nyquist row (summed, as GalSim wraps)
                row = jy % nout
                mrow = (-jy) % nout
                for ix in range(h + 1):
                    di = d_img[s, iy, ix]
                    dn = d_n[s, iy, ix]
                    if di == 0.0 and dn == 0.0:
                        continue
                    if separable:
                        va = complex(sep[s, iy, ix, 0], sep[s, iy, ix, 1])
                        vc = complex(sep[s, iy, ix, 2], sep[s, iy, ix, 3])
                    else:
                        va, vc = _gather2t(grid, ry0[s, iy, ix], rx0[s, iy, ix], rwx[s, iy],
                                           rwy[s, iy], ix, 0)
                    if ti >= 0:
                        _put(out, i, ti, row, mrow, ix, nout, nyq_sum,
                             va * di * ph_img_x[i, s, ix] * ph_img_y[i, s, iy])
                    if tn >= 0:
                        _put(out, i, tn, row, mrow, ix, nout, nyq_sum,
                             vc * dn * ph_n_x[i, s, ix] * ph_n_y[i, s, iy])


@nb.njit(cache=True)
def extend_all(img, noise, psf, psf_index, need_psf, has_noise, fused, rot, npad, oy, ox, out):
    """The interleaved, periodically extended full k planes, all channels in one pass.

    ``out[i, e_y, e_x, ch]`` is a transform (an rfft2 half plane) at ``m = (e_x - ox,
    e_y - oy)`` (the PSF of channel 3 at ``rot[i] m``, an integer lattice rotation); the
    negative-kx half comes from Hermitian symmetry.

    Channels: image, noise (zero unless ``has_noise``), PSF, and the PSF re-indexed by
    the lattice rotation ``rot[i]`` (zero unless ``fused``). One pass writes each
    extended node's 64 bytes at once instead of four strided passes. Object ``i``'s PSF is
    ``psf[psf_index[i]]``; its PSF channels are left unwritten unless ``need_psf[i]``.
    """
    n = img.shape[0]
    ey_n = out.shape[1]
    ex_n = out.shape[2]
    nh = npad // 2
    span = 2 * (oy + ox) + 2
    wrap = np.empty(2 * span + 1, np.int64)  # v mod npad without integer division
    for v in range(-span, span + 1):
        wrap[v + span] = v % npad
    zero = 0j
    for i in range(n):
        a, b = rot[i, 0, 0], rot[i, 0, 1]
        c, d = rot[i, 1, 0], rot[i, 1, 1]
        p = psf_index[i]
        with_psf = need_psf[i]
        for ey in range(ey_n):
            my = ey - oy
            for ex in range(ex_n):
                mx = ex - ox
                tx = wrap[mx + span]
                ty = wrap[my + span]
                if tx <= nh:
                    out[i, ey, ex, 0] = img[i, ty, tx]
                    out[i, ey, ex, 1] = noise[i, ty, tx] if has_noise else zero
                    if with_psf:
                        out[i, ey, ex, 2] = psf[p, ty, tx]
                else:
                    ty = wrap[span - ty]
                    tx = npad - tx
                    out[i, ey, ex, 0] = img[i, ty, tx].conjugate()
                    out[i, ey, ex, 1] = noise[i, ty, tx].conjugate() if has_noise else zero
                    if with_psf:
                        out[i, ey, ex, 2] = psf[p, ty, tx].conjugate()
                if not with_psf:
                    continue
                if fused:
                    tx = wrap[a * mx + b * my + span]
                    ty = wrap[c * mx + d * my + span]
                    if tx <= nh:
                        out[i, ey, ex, 3] = psf[p, ty, tx]
                    else:
                        out[i, ey, ex, 3] = psf[p, wrap[span - ty], npad - tx].conjugate()
                else:
                    out[i, ey, ex, 3] = zero
