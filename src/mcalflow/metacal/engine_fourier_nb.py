"""Numba kernels of the Fourier engine: k-space gathers and the metacal spectra.

The arithmetic over plain arrays lives here; :mod:`engine_fourier` validates inputs,
builds the grids and explains the method. Grids are stored "extended": the full
(Hermitian-completed) k plane of each padded transform, repeated periodically over a
margin, so a gather is a plain ``w x w`` window with no wrapping or branches.

Gathers are single precision, like the transforms they read: the four interleaved
complex channels of a node (image, noise, PSF, rotated PSF) are 8 floats, one SIMD
register, so one gather serves both paths of a type; sums of 36 positive weights add
~1e-7 relative rounding, the same as the float32 FFTs. Weights are computed in double
and stored in single; the per-point arithmetic (deconvolution, kernel, phases) is double.
"""

from __future__ import annotations

import numba as nb
import numpy as np

#: width (grid nodes per axis) of the k-space interpolation kernel, a compile-time
#: constant of the gathers (a fixed trip count lets LLVM unroll the tap loops: ~20%
#: faster). 6 leaves 6e-6 of the noise sigma in the images and 3e-5 in noiseless m; 5 is
#: 15% faster but its 6e-5 image error, amplified 1/(2 step) in the response, biases m
#: by 2.5e-4
KERNEL_WIDTH = 6


@nb.njit(cache=True, inline="always")
def _weights(t, coeffs, out):
    """Kernel weights of the ``w`` grid nodes around grid coordinate ``t``.

    Returns the index of the first node; ``out[l]`` is the weight of node ``i0 + l``.
    Each tap's weight is a polynomial in the centred fractional offset,
    ``coeffs[d, l]`` (highest power first), evaluated by Horner (double precision):
    much cheaper than ``exp(sqrt(.))``.
    """
    deg = coeffs.shape[0]
    w = coeffs.shape[1]
    i0 = int(np.ceil(t - 0.5 * w))
    x = t - i0 - 0.5 * w + 0.5  # in (-1/2, 1/2]
    for tap in range(w):
        acc = coeffs[0, tap]
        for d in range(1, deg):
            acc = acc * x + coeffs[d, tap]
        out[tap] = acc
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
def _gather8(g, y0, x0, wxt, wyt, ix):
    """``sum_{r,c} wy[r] wx[c] g[y0 + r, x0 + c, 0:8]``, the 4 channels of a node at once.

    ``g`` is the float32 view of one grid (re, im of each channel adjacent) and the
    weights of point ``ix`` are ``wxt[tap, ix]``, ``wyt[tap, ix]`` (row tables).
    """
    w = KERNEL_WIDTH
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = np.float32(0.0)
    for r in range(w):
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
        yy = y0 + r
        for c in range(w):
            wc = wxt[c, ix]
            xx = x0 + c
            s0 += wc * g[yy, xx, 0]
            s1 += wc * g[yy, xx, 1]
            s2 += wc * g[yy, xx, 2]
            s3 += wc * g[yy, xx, 3]
            s4 += wc * g[yy, xx, 4]
            s5 += wc * g[yy, xx, 5]
            s6 += wc * g[yy, xx, 6]
            s7 += wc * g[yy, xx, 7]
        wr = wyt[r, ix]
        a0 += wr * s0
        a1 += wr * s1
        a2 += wr * s2
        a3 += wr * s3
        a4 += wr * s4
        a5 += wr * s5
        a6 += wr * s6
        a7 += wr * s7
    return (complex(a0, a1), complex(a2, a3), complex(a4, a5), complex(a6, a7))


@nb.njit(cache=True, inline="always")
def _gather_psf(g, y0, x0, wx, wy):
    """The PSF channel (floats 4, 5) alone at one point, weights ``wx``, ``wy``."""
    w = KERNEL_WIDTH
    a0 = a1 = np.float32(0.0)
    for r in range(w):
        s0 = s1 = np.float32(0.0)
        yy = y0 + r
        for c in range(w):
            wc = wx[c]
            s0 += wc * g[yy, x0 + c, 4]
            s1 += wc * g[yy, x0 + c, 5]
        a0 += wy[r] * s0
        a1 += wy[r] * s1
    return complex(a0, a1)


@nb.njit(cache=True, inline="always")
def _row_weights(m0, m1, ky, h, dk_out, inv_d, coeffs, off, i0, frac, acc, wt):
    """Kernel weights along one output row for the coordinate ``q = m0 kx + m1 ky``.

    ``i0[ix]`` is the first grid node (plus ``off``) and ``wt[tap, ix]`` the weight of
    node ``i0 + tap`` at ``kx = ix dk_out``: the polynomials of :func:`_weights`,
    evaluated in double (``acc``) with the row's points innermost so that they vectorise.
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
            acc[ix] = c0
        for d in range(1, deg):
            cd = coeffs[d, tap]
            for ix in range(h + 1):
                acc[ix] = acc[ix] * frac[ix] + cd
        for ix in range(h + 1):
            wt[tap, ix] = acc[ix]


@nb.njit(cache=True, inline="always")
def _two_pass(grid, h, hmax, tab_x, tab_y, tab_x0, tab_y0, xrows, sep):
    """All 4 channels of an axis-aligned set on the drawn half plane, in two passes.

    The ``w x w`` gather factorises: interpolate in kx on every grid row the set
    reaches, then in ky (a long contiguous sum): ~3x fewer operations than per-point
    gathers. ``sep[iy, ix, :]`` receives the 8 floats of point ``(ix, iy)``.
    """
    w = KERNEL_WIDTH
    ylo = tab_y0[hmax - h]
    yhi = ylo
    for iy in range(hmax - h, hmax + h + 1):
        ylo = min(ylo, tab_y0[iy])
        yhi = max(yhi, tab_y0[iy])
    for yy in range(ylo, yhi + w):
        for ix in range(h + 1):
            x0 = tab_x0[ix]
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
            for c in range(w):
                wc = tab_x[ix, c]
                s0 += wc * grid[yy, x0 + c, 0]
                s1 += wc * grid[yy, x0 + c, 1]
                s2 += wc * grid[yy, x0 + c, 2]
                s3 += wc * grid[yy, x0 + c, 3]
                s4 += wc * grid[yy, x0 + c, 4]
                s5 += wc * grid[yy, x0 + c, 5]
                s6 += wc * grid[yy, x0 + c, 6]
                s7 += wc * grid[yy, x0 + c, 7]
            xrows[yy, ix, 0] = s0
            xrows[yy, ix, 1] = s1
            xrows[yy, ix, 2] = s2
            xrows[yy, ix, 3] = s3
            xrows[yy, ix, 4] = s4
            xrows[yy, ix, 5] = s5
            xrows[yy, ix, 6] = s6
            xrows[yy, ix, 7] = s7
    for iy in range(hmax - h, hmax + h + 1):
        y0 = tab_y0[iy]
        for ix in range(h + 1):
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
            for r in range(w):
                wr = tab_y[iy, r]
                yr = y0 + r
                s0 += wr * xrows[yr, ix, 0]
                s1 += wr * xrows[yr, ix, 1]
                s2 += wr * xrows[yr, ix, 2]
                s3 += wr * xrows[yr, ix, 3]
                s4 += wr * xrows[yr, ix, 4]
                s5 += wr * xrows[yr, ix, 5]
                s6 += wr * xrows[yr, ix, 6]
                s7 += wr * xrows[yr, ix, 7]
            sep[iy, ix, 0] = s0
            sep[iy, ix, 1] = s1
            sep[iy, ix, 2] = s2
            sep[iy, ix, 3] = s3
            sep[iy, ix, 4] = s4
            sep[iy, ix, 5] = s5
            sep[iy, ix, 6] = s6
            sep[iy, ix, 7] = s7


# contraction (FMA) only: no reassociation, so every sum is evaluated in source order and
# an object's bits do not depend on how the compiler arranged its loops (reassociation
# was also ~10% slower here); no nnan/ninf, so a vanishing PSF transform is still detected
_FAST = {"contract"}
# error_model="numpy": no ZeroDivisionError branches (every divisor is tested first)


@nb.njit(cache=True, fastmath=_FAST, error_model="numpy")
def metacal_spectra(
    img, noise, psf, psf_index, rot, npad, ey_n, ex_n, has_noise, fused, oy, ox, dgrid, coeffs,
    set_mt, set_img_out, set_noise_out, rot_t, ph_img_x, ph_img_y, ph_n_x, ph_n_y,
    kern, jinv_t, maxk2, uhat_table, uhat_dk, use_uhat, nout, half, nyq_sum,
    same_geometry, out, bad,
):
    """Metacal spectra of every object and type on the output half plane.

    At every point ``q = M^T k`` of every set one gather reads all four channels; the
    image path of the set's type adds ``A conj(B) / |B|^2 K`` and its noise path
    ``C conj(E) / |E|^2 K`` (E: rotated PSF), both times the centring phases, zero
    beyond the PSF's maxk. Interpolation weights depend only on the Jacobian and the
    drawn range: they are reused from the previous object when ``same_geometry[i]``
    (same values either way, so an object's output does not depend on its batch).

    Parameters
    ----------
    img, noise, psf : complex64 (N or P, Np, Np // 2 + 1)
        Deapodised rfft2 half planes of the images, noise fields and distinct PSFs;
        object ``i``'s PSF is ``psf[psf_index[i]]``. Each object's four channels are
        interleaved and periodically extended by :func:`_extend` into one reused
        ``(ey_n, ex_n, 8)`` float32 grid just before its gathers (it stays in cache):
        image, noise, PSF and, when the object's ``Q`` is a lattice rotation (``rot``,
        integer), the PSF rotated onto itself (``B[Q^T m]``, sharing the taps and weights
        of the others; otherwise ``B(Q^T q)`` is a second gather of the PSF channel).
        Channels without data are zero.
    npad : int
        Size of the padded transforms.
    ey_n, ex_n : int
        Extended grid shape: ``2 oy + 1`` rows, ``ox + oy + 1`` columns.
    has_noise : bool
        Whether channel 1 (noise) holds data.
    fused : bool (N,)
        Whether channel 3 (rotated PSF) holds data (the object's ``Q`` is a lattice
        rotation).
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
        x-interpolant transform; ``use_uhat[i]`` when object i's rotated PSF is off the
        pixel lattice, so that the interpolant's transform does not cancel in its noise
        path.
    nout : int
        Output FFT size.
    half : int (N,)
        Drawn k range of each object in output grid steps (``nout // 2`` unless its maxk
        exceeds the Nyquist frequency); the drawn plane is wrapped onto the output grid
        as GalSim does (k-space aliasing = exact sampling in real space).
    nyq_sum : bool
        Add the mirrored kx = -pi term to the Nyquist column (aliasing) instead of
        leaving the half-plane value alone.
    same_geometry : bool (N,)
        Object ``i`` has the Jacobian and ``half`` of object ``i - 1``.
    out : complex (N, ntypes, nout, nout // 2 + 1)
        Accumulated spectra in FFT row order (rfft2 layout); must be zero on entry.
    bad : bool (N,)
        Set where a deconvolution hit a zero PSF transform.
    """
    nsets = set_mt.shape[1]
    w = coeffs.shape[1]
    hmax = kern.shape[2] - 1
    vx = np.empty(w, np.float32)
    vy = np.empty(w, np.float32)
    wk = np.empty(w)
    dk_out = 2.0 * np.pi / nout
    inv_d = 1.0 / dgrid
    # axis-aligned sets (q_x from kx only, q_y from ky only): weights tabulated per
    # column and row, interpolated in two passes
    tab_x = np.empty((nsets, hmax + 1, w), np.float32)
    tab_y = np.empty((nsets, 2 * hmax + 1, w), np.float32)
    tab_x0 = np.empty((nsets, hmax + 1), np.int64)
    tab_y0 = np.empty((nsets, 2 * hmax + 1), np.int64)
    grid = np.empty((ey_n, ex_n, 8), np.float32)
    span = 2 * (oy + ox) + 2
    wrap = np.empty(2 * span + 1, np.int64)  # v mod npad without integer division
    for v in range(-span, span + 1):
        wrap[v + span] = v % npad
    xrows = np.empty((ey_n, hmax + 1, 8), np.float32)
    sep = np.empty((2 * hmax + 1, hmax + 1, 8), np.float32)
    # other sets: weights per point, in row tables
    rx0 = np.empty((nsets, 2 * hmax + 1, hmax + 1), np.int64)
    ry0 = np.empty((nsets, 2 * hmax + 1, hmax + 1), np.int64)
    rfrac = np.empty(hmax + 1)
    racc = np.empty(hmax + 1)
    rwx = np.empty((nsets, 2 * hmax + 1, w, hmax + 1), np.float32)
    rwy = np.empty((nsets, 2 * hmax + 1, w, hmax + 1), np.float32)
    for i in range(half.shape[0]):
        _extend(img[i], noise[i] if has_noise else img[i], psf[psf_index[i]], has_noise,
                fused[i], rot[i], npad, oy, ox, wrap, span, grid)
        h = half[i]
        kmax2 = maxk2[i]
        ja, jb, jc, jd = jinv_t[i, 0, 0], jinv_t[i, 0, 1], jinv_t[i, 1, 0], jinv_t[i, 1, 1]
        ra, rb, rc, rd = rot_t[i, 0, 0], rot_t[i, 0, 1], rot_t[i, 1, 0], rot_t[i, 1, 1]
        new_weights = i == 0 or not same_geometry[i]
        for s in range(nsets):
            ti = set_img_out[s]
            tn = set_noise_out[s] if has_noise else -1
            if ti < 0 and tn < 0:
                continue
            ma, mb = set_mt[i, s, 0, 0], set_mt[i, s, 0, 1]
            mc, md = set_mt[i, s, 1, 0], set_mt[i, s, 1, 1]
            separable = mb == 0.0 and mc == 0.0
            if separable:
                if new_weights:
                    for ix in range(hmax + 1):
                        tab_x0[s, ix] = _weights(ma * ix * dk_out * inv_d, coeffs, wk) + ox
                        for tap in range(w):
                            tab_x[s, ix, tap] = wk[tap]
                    for iy in range(2 * hmax + 1):
                        tab_y0[s, iy] = _weights(md * (iy - hmax) * dk_out * inv_d, coeffs,
                                                 wk) + oy
                        for tap in range(w):
                            tab_y[s, iy, tap] = wk[tap]
                _two_pass(grid, h, hmax, tab_x[s], tab_y[s], tab_x0[s], tab_y0[s], xrows, sep)
            for iy in range(hmax - h, hmax + h + 1):
                jy = iy - hmax
                ky = jy * dk_out
                # wrapped target of (kx, ky) and of its Hermitian mirror: rows -pi and +pi
                # both land on the Nyquist row (summed, as GalSim wraps)
                row = jy % nout
                mrow = (-jy) % nout
                if not separable and new_weights:
                    _row_weights(ma, mb, ky, h, dk_out, inv_d, coeffs, ox, rx0[s, iy],
                                 rfrac, racc, rwx[s, iy])
                    _row_weights(mc, md, ky, h, dk_out, inv_d, coeffs, oy, ry0[s, iy],
                                 rfrac, racc, rwy[s, iy])
                for ix in range(h + 1):
                    kx = ix * dk_out
                    qx = ma * kx + mb * ky
                    qy = mc * kx + md * ky
                    ux = ja * qx + jb * qy
                    uy = jc * qx + jd * qy
                    if ux * ux + uy * uy > kmax2:
                        continue
                    if separable:
                        va = complex(sep[iy, ix, 0], sep[iy, ix, 1])
                        vc = complex(sep[iy, ix, 2], sep[iy, ix, 3])
                        vb = complex(sep[iy, ix, 4], sep[iy, ix, 5])
                        ve = complex(sep[iy, ix, 6], sep[iy, ix, 7])
                    else:
                        va, vc, vb, ve = _gather8(grid, ry0[s, iy, ix], rx0[s, iy, ix],
                                                  rwx[s, iy], rwy[s, iy], ix)
                    g = kern[i, iy, ix]
                    if ti >= 0:
                        den = vb.real * vb.real + vb.imag * vb.imag
                        if den == 0.0:
                            bad[i] = True
                        else:
                            d = vb.conjugate() * (1.0 / den) * g
                            _put(out, i, ti, row, mrow, ix, nout, nyq_sum,
                                 va * d * ph_img_x[i, s, ix] * ph_img_y[i, s, iy])
                    if tn < 0:
                        continue
                    px = ra * qx + rb * qy
                    py = rc * qx + rd * qy
                    if not fused[i]:
                        # rotated PSF off the lattice: B(Q^T q), a second gather
                        x1 = _weights(px * inv_d, coeffs, wk) + ox
                        for tap in range(w):
                            vx[tap] = wk[tap]
                        y1 = _weights(py * inv_d, coeffs, wk) + oy
                        for tap in range(w):
                            vy[tap] = wk[tap]
                        ve = _gather_psf(grid, y1, x1, vx, vy)
                    den = ve.real * ve.real + ve.imag * ve.imag
                    if den == 0.0:
                        bad[i] = True
                        continue
                    z = ve.conjugate() * (1.0 / den) * g
                    if use_uhat[i]:
                        num = _uhat(qx, uhat_table, uhat_dk) * _uhat(qy, uhat_table, uhat_dk)
                        dd = _uhat(px, uhat_table, uhat_dk) * _uhat(py, uhat_table, uhat_dk)
                        if dd == 0.0:
                            bad[i] = True
                            continue
                        z *= num / dd
                    _put(out, i, tn, row, mrow, ix, nout, nyq_sum,
                         vc * z * ph_n_x[i, s, ix] * ph_n_y[i, s, iy])


@nb.njit(cache=True, inline="always")
def _extend(img, noise, psf, has_noise, fused, rot, npad, oy, ox, wrap, span, out):
    """One object's interleaved, periodically extended full k planes (float32 view).

    ``out[e_y, e_x, 2 ch:2 ch + 2]`` is channel ``ch`` (re, im) at ``m = (e_x - ox,
    e_y - oy)``: image, noise (zero unless ``has_noise``), PSF, and the PSF at ``rot m``
    (an integer lattice rotation; zero unless ``fused``). The inputs are rfft2 half
    planes; the negative-kx half comes from Hermitian symmetry. ``wrap[v + span]`` is
    ``v mod npad``.
    """
    nh = npad // 2
    a, b = rot[0, 0], rot[0, 1]
    c, d = rot[1, 0], rot[1, 1]
    for ey in range(out.shape[0]):
        my = ey - oy
        for ex in range(out.shape[1]):
            mx = ex - ox
            tx = wrap[mx + span]
            ty = wrap[my + span]
            if tx <= nh:
                zi = img[ty, tx]
                zn = noise[ty, tx]
                zp = psf[ty, tx]
            else:
                ty = wrap[span - ty]
                tx = npad - tx
                zi = img[ty, tx].conjugate()
                zn = noise[ty, tx].conjugate()
                zp = psf[ty, tx].conjugate()
            out[ey, ex, 0] = zi.real
            out[ey, ex, 1] = zi.imag
            if has_noise:
                out[ey, ex, 2] = zn.real
                out[ey, ex, 3] = zn.imag
            else:
                out[ey, ex, 2] = 0.0
                out[ey, ex, 3] = 0.0
            out[ey, ex, 4] = zp.real
            out[ey, ex, 5] = zp.imag
            if fused:
                tx = wrap[a * mx + b * my + span]
                ty = wrap[c * mx + d * my + span]
                if tx <= nh:
                    zr = psf[ty, tx]
                else:
                    zr = psf[wrap[span - ty], npad - tx].conjugate()
                out[ey, ex, 6] = zr.real
                out[ey, ex, 7] = zr.imag
            else:
                out[ey, ex, 6] = 0.0
                out[ey, ex, 7] = 0.0
