"""Numba kernels of the Fourier engine: k-space gathers and the metacal spectra.

The arithmetic over plain arrays lives here; :mod:`engine_fourier` validates inputs,
builds the grids and explains the method. Grids are stored "extended": the full
(Hermitian-completed) k plane of each padded transform, repeated periodically over a
margin, so a gather is a plain ``w x w`` window with no wrapping or branches.

Gathers are single precision, like the transforms they read: the three interleaved
complex channels of a node (image, noise, PSF) are 6 contiguous floats of an 8-float
lane block (``NLANE``; the last two hold the rotated PSF of an off-lattice fixnoise), so
one gather serves both
paths of a set and its 8 sums are one 256-bit vector per tap; sums of 36 positive
weights add ~1e-7 relative rounding, the same as the float32 FFTs. Weights are computed
in double and stored in single; the per-point arithmetic (deconvolution, kernel, phases)
is double.

*Indices.* Grid, table and row reads use unsigned (uint64) indices or flat offsets:
with a signed index numba emits a negative-index wraparound select per access (the
value is not known to be >= 0 when it comes from a table), which keeps LLVM from
vectorising or even schedules the tap loops poorly. Every such index is >= 0 by
construction (the extended grids make every window lie inside them), so the values
read are the same. Off the lattice, the noise path reads the rotated PSF from lanes 6, 7
(:func:`_rotated_psf_lanes`: its grid by four 1-d passes); the fallback PSF-only gather of
strongly skewed pixels reads a contiguous copy of the PSF channel (``_psf_plane``).

*Vectorisation.* The kernel is compiled with LLVM's SLP (straight-line) vectoriser on,
which numba leaves off by default (since numba #8705, over a miscompilation elsewhere):
:func:`_compile_with_slp` turns it on for this dispatcher's compilations only, under
numba's compiler lock. The lane sums then become vector FMAs, 2.1x faster with 6 lanes
and 2.9x with 8 (measured on the 51x51 gathers; the whole kernel 1.5x on a sheared
WCS). No reassociation: every lane is summed in source order, so the axis-aligned
results are bitwise those of the scalar build, and elsewhere they differ by float32
rounding (6e-8 of the largest spectrum value, where FMA contraction differs).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np
from numba.core import config as _numba_config
from numba.core.compiler_lock import global_compiler_lock

#: width (grid nodes per axis) of the k-space interpolation kernel, a compile-time
#: constant of the gathers (a fixed trip count lets LLVM unroll the tap loops: ~20%
#: faster). 6 leaves 6e-6 of the noise sigma in the images and 3e-5 in noiseless m; 5 is
#: 15% faster but its 6e-5 image error, amplified 1/(2 step) in the response, biases m
#: by 2.5e-4
KERNEL_WIDTH = 6
#: floats per grid node: image, noise, PSF (re, im each) and the PSF rotated for fixnoise
#: where it is off the pixel lattice (else zero or unused), so that a tap's sums are one
#: 8-float vector; a point's gathered values keep the same layout
NLANE = 8
#: terms of the per-tap polynomial approximating the kernel (degree 8), a compile-time
#: constant like the width: the Horner chain is then unrolled and the row tables'
#: evaluation vectorises over the row's points (5x faster than a run-time degree)
POLY_TERMS = 9


def _compile_with_slp(dispatcher: Any) -> Any:
    """Make ``dispatcher`` compile (or load from cache) with LLVM's SLP vectoriser on.

    numba reads ``config.SLP_VECTORIZE`` when it builds a pass manager, i.e. during each
    compilation; the flag is set only while this dispatcher compiles, under numba's
    global compiler lock (re-entrant), so no other function is compiled with it.
    Cache entries of this dispatcher are therefore always SLP builds.

    Parameters
    ----------
    dispatcher : numba Dispatcher

    Returns
    -------
    The same dispatcher, whose ``compile`` is wrapped.
    """
    plain = dispatcher.compile

    def compile_slp(sig):
        with global_compiler_lock:
            saved = _numba_config.SLP_VECTORIZE
            _numba_config.SLP_VECTORIZE = 1
            try:
                return plain(sig)
            finally:
                _numba_config.SLP_VECTORIZE = saved

    dispatcher.compile = compile_slp
    return dispatcher


@nb.njit(cache=True, inline="always")
def _weights(t, coeffs, out):
    """Kernel weights of the ``w`` grid nodes around grid coordinate ``t``.

    Returns the index of the first node; ``out[l]`` is the weight of node ``i0 + l``.
    Each tap's weight is a polynomial in the centred fractional offset,
    ``coeffs[d, l]`` (highest power first), evaluated by Horner in double precision
    (``out`` may be single: only the result is rounded): much cheaper than
    ``exp(sqrt(.))``.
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
def _put_row(out, row, mrow, ix, nout, nyq_sum, z):
    """Add one drawn k value to an rfft2 half plane ``out``, wrapping beyond Nyquist."""
    nyq = nout // 2
    if ix < nyq:
        out[row, ix] += z
    elif ix == nyq:
        out[row, ix] += z
        if nyq_sum:
            out[mrow, ix] += z.conjugate()
    else:
        out[mrow, nout - ix] += z.conjugate()


@nb.njit(cache=True, inline="always")
def _gather8(g, rs, y0, x0, wxt, wyt, ix, out):
    """``out[:] = sum_{r,c} wy[r] wx[c] g[y0 + r, x0 + c, 0:8]``: a node's 8 lanes.

    ``g`` is one float32 grid flattened (re, im of each channel adjacent; ``rs`` floats
    per grid row, uint64) and the weights of point ``ix`` (uint64) are ``wxt[tap, ix]``,
    ``wyt[tap, ix]`` (row tables). Eight scalar accumulators, summed in source order
    (SLP makes them one vector). Flat unsigned offsets and indices: see *Indices* in the
    module docstring (a signed ``ix`` from a row's run-time start costs a wraparound
    select per weight read: the gathers were 6% slower).
    """
    w = KERNEL_WIDTH
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = np.float32(0.0)
    base0 = np.uint64(y0) * rs + np.uint64(x0) * np.uint64(NLANE)
    for r in range(w):
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
        b = base0 + np.uint64(r) * rs
        for c in range(w):
            wc = wxt[np.uint64(c), ix]
            p = b + np.uint64(NLANE * c)
            s0 += wc * g[p]
            s1 += wc * g[p + np.uint64(1)]
            s2 += wc * g[p + np.uint64(2)]
            s3 += wc * g[p + np.uint64(3)]
            s4 += wc * g[p + np.uint64(4)]
            s5 += wc * g[p + np.uint64(5)]
            s6 += wc * g[p + np.uint64(6)]
            s7 += wc * g[p + np.uint64(7)]
        wr = wyt[np.uint64(r), ix]
        a0 += wr * s0
        a1 += wr * s1
        a2 += wr * s2
        a3 += wr * s3
        a4 += wr * s4
        a5 += wr * s5
        a6 += wr * s6
        a7 += wr * s7
    out[0] = a0
    out[1] = a1
    out[2] = a2
    out[3] = a3
    out[4] = a4
    out[5] = a5
    out[6] = a6
    out[7] = a7


@nb.njit(cache=True, inline="always")
def _horner_rows(frac, lo, hi, coeffs, wt):
    """``wt[tap, ix]`` = tap polynomial at ``frac[ix]`` for ``lo <= ix <= hi`` (Horner in
    double, stored as wt's type).

    The points are innermost and the chain's length is the constant ``POLY_TERMS``, so
    the loop vectorises over the row (the same values as :func:`_weights`).
    """
    for tap in range(KERNEL_WIDTH):
        for ix in range(lo, hi + 1):
            u = np.uint64(ix)  # unsigned: see *Indices* (a signed ix from a run-time lo
            x = frac[u]  # keeps the loop scalar, 2.4x slower)
            acc = coeffs[0, tap]
            for d in range(1, POLY_TERMS):
                acc = acc * x + coeffs[d, tap]
            wt[np.uint64(tap), u] = acc


@nb.njit(cache=True, inline="always")
def _row_weights(m0, m1, ky, lo, hi, dk_out, inv_d, coeffs, off, i0, frac, wt):
    """Kernel weights along one output row for the coordinate ``q = m0 kx + m1 ky``.

    ``i0[ix]`` is the first grid node (plus ``off``) and ``wt[tap, ix]`` the weight of
    node ``i0 + tap`` at ``kx = ix dk_out``, for ``lo <= ix <= hi``: the polynomials of
    :func:`_weights`, evaluated in double with the row's points innermost so that they
    vectorise.
    """
    w = KERNEL_WIDTH
    for ix in range(lo, hi + 1):
        u = np.uint64(ix)
        # int32 both ways: AVX2 converts four at once (int64 one by one), same values
        t = (m0 * (np.int32(ix) * dk_out) + m1 * ky) * inv_d
        j = np.ceil(t - 0.5 * w)
        frac[u] = t - j - 0.5 * w + 0.5
        i0[u] = np.int32(j) + off
    _horner_rows(frac, lo, hi, coeffs, wt)


@nb.njit(cache=True, inline="always")
def _rot_row_weights(mt, rot_t, ky, lo, hi, dk_out, inv_d, coeffs, ox, oy, x0, y0, fx, fy,
                     wx, wy):
    """Kernel weights of the rotated-PSF points ``p = Q^T M^T k`` along one output row.

    ``x0[ix]``, ``y0[ix]`` are the first grid nodes (plus ``ox``, ``oy``) and ``wx[tap,
    ix]``, ``wy[tap, ix]`` the weights at ``kx = ix dk_out`` for ``lo <= ix <= hi`` (the
    row's points inside the PSF maxk); ``p`` is evaluated as ``Q^T (M^T k)``.
    """
    w = KERNEL_WIDTH
    for ix in range(lo, hi + 1):
        kx = ix * dk_out
        qx = mt[0, 0] * kx + mt[0, 1] * ky
        qy = mt[1, 0] * kx + mt[1, 1] * ky
        tx = (rot_t[0, 0] * qx + rot_t[0, 1] * qy) * inv_d
        ty = (rot_t[1, 0] * qx + rot_t[1, 1] * qy) * inv_d
        jx = np.ceil(tx - 0.5 * w)
        jy = np.ceil(ty - 0.5 * w)
        fx[ix] = tx - jx - 0.5 * w + 0.5
        fy[ix] = ty - jy - 0.5 * w + 0.5
        x0[ix] = int(jx) + ox
        y0[ix] = int(jy) + oy
    _horner_rows(fx, lo, hi, coeffs, wx)
    _horner_rows(fy, lo, hi, coeffs, wy)


@nb.njit(cache=True, inline="always")
def _uhat_ratio_row(mt, rot_t, ky, lo, hi, dk_out, table, dk, out, jtab, ftab, vtab):
    """``U(q) / U(Q^T q)`` along one output row (NaN where the denominator vanishes).

    The interpolant factor of the off-lattice noise path, ``q = M^T k``, with ``U`` the
    tabulated 1-d transform of the x interpolant (linear interpolation in ``|k|``, zero
    beyond the table) at each of the four coordinates. It depends on the geometry only
    and is tabulated with the weights, for ``lo <= ix <= hi``. Three loops (positions,
    table reads, ratio) so that the table reads vectorise as gathers; ``jtab`` (int32),
    ``ftab``, ``vtab`` (4, > hi) are scratch.
    """
    lim = table.shape[0] - 1
    for ix in range(lo, hi + 1):
        ui = np.uint64(ix)
        kx = np.int32(ix) * dk_out  # int32: converted four at once, same value
        qx = mt[0, 0] * kx + mt[0, 1] * ky
        qy = mt[1, 0] * kx + mt[1, 1] * ky
        px = rot_t[0, 0] * qx + rot_t[0, 1] * qy
        py = rot_t[1, 0] * qx + rot_t[1, 1] * qy
        for c in range(4):
            k = qx if c == 0 else (qy if c == 1 else (px if c == 2 else py))
            u = abs(k) / dk
            inside = u < lim
            us = u if inside else 0.0
            j = np.int32(us)  # int32: AVX2 converts 4 at once (int64: one by one)
            jtab[np.uint64(c), ui] = j
            ftab[np.uint64(c), ui] = (us - j) if inside else np.nan  # NaN: beyond the table
    for c in range(4):
        uc = np.uint64(c)
        for ix in range(lo, hi + 1):
            ui = np.uint64(ix)
            j = np.uint64(jtab[uc, ui])
            f = ftab[uc, ui]
            v = table[j] * (1.0 - f) + table[j + np.uint64(1)] * f
            vtab[uc, ui] = v if f == f else 0.0
    for ix in range(lo, hi + 1):
        ui = np.uint64(ix)
        num = vtab[np.uint64(0), ui] * vtab[np.uint64(1), ui]
        dd = vtab[np.uint64(2), ui] * vtab[np.uint64(3), ui]
        out[ui] = num / dd if dd != 0.0 else np.nan


@nb.njit(cache=True, inline="always")
def _two_pass(grid, h, hmax, tab_x, tab_y, tab_x0, tab_y0, xrows, vals):
    """All lanes of an axis-aligned set on the drawn half plane, in two passes.

    The ``w x w`` gather factorises: interpolate in kx on every grid row the set
    reaches, then in ky: ~3x fewer operations than per-point gathers (same sums
    otherwise). ``vals[iy, ix, :]`` receives the 8 lanes of point ``(ix, iy)`` (lanes
    6, 7 are the grid's zeros until the rotated PSF is gathered there).
    """
    w = KERNEL_WIDTH
    ylo = tab_y0[hmax - h]
    yhi = ylo
    for iy in range(hmax - h, hmax + h + 1):
        ylo = min(ylo, tab_y0[iy])
        yhi = max(yhi, tab_y0[iy])
    for yy in range(ylo, yhi + w):
        for ix in range(h + 1):
            x0 = np.uint64(tab_x0[ix])
            uy = np.uint64(yy)
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
            for c in range(w):
                wc = tab_x[ix, c]
                xx = x0 + np.uint64(c)
                s0 += wc * grid[uy, xx, np.uint64(0)]
                s1 += wc * grid[uy, xx, np.uint64(1)]
                s2 += wc * grid[uy, xx, np.uint64(2)]
                s3 += wc * grid[uy, xx, np.uint64(3)]
                s4 += wc * grid[uy, xx, np.uint64(4)]
                s5 += wc * grid[uy, xx, np.uint64(5)]
                s6 += wc * grid[uy, xx, np.uint64(6)]
                s7 += wc * grid[uy, xx, np.uint64(7)]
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
                yr = np.uint64(y0) + np.uint64(r)
                ux = np.uint64(ix)
                s0 += wr * xrows[yr, ux, np.uint64(0)]
                s1 += wr * xrows[yr, ux, np.uint64(1)]
                s2 += wr * xrows[yr, ux, np.uint64(2)]
                s3 += wr * xrows[yr, ux, np.uint64(3)]
                s4 += wr * xrows[yr, ux, np.uint64(4)]
                s5 += wr * xrows[yr, ux, np.uint64(5)]
                s6 += wr * xrows[yr, ux, np.uint64(6)]
                s7 += wr * xrows[yr, ux, np.uint64(7)]
            vals[iy, ix, 0] = s0
            vals[iy, ix, 1] = s1
            vals[iy, ix, 2] = s2
            vals[iy, ix, 3] = s3
            vals[iy, ix, 4] = s4
            vals[iy, ix, 5] = s5
            vals[iy, ix, 6] = s6
            vals[iy, ix, 7] = s7


# contraction (FMA) only: no reassociation, so every sum is evaluated in source order and
# an object's bits do not depend on how the compiler arranged its loops (reassociation
# was also ~10% slower here); no nnan/ninf, so a vanishing PSF transform is still detected
_FAST = {"contract"}
# error_model="numpy": no ZeroDivisionError branches (every divisor is tested first)


class Grids(NamedTuple):
    """What the gathers read: the forward transforms and the extended-grid layout.

    Attributes
    ----------
    img, noise, psf : complex64 (N or P, Np, Np // 2 + 1)
        Deapodised rfft2 half planes of the images, noise fields and distinct PSFs
        (``noise`` is ``img`` again when there is no noise field); object ``i``'s PSF is
        ``psf[psf_index[i]]``. Each object's channels are interleaved and periodically
        extended by :func:`_extend` into one reused ``(ey_n, ex_n, NLANE)`` float32 grid
        just before its gathers (it stays in cache). ``Np`` (the padded size) is
        ``img.shape[1]``; the grid spacing is ``2 pi / Np`` (rad / pixel).
    psf_index : int64 (N,)
    has_noise : bool
        Whether there is a noise field (else there is no noise path).
    oy, ox : int
        Extended indices of k = 0.
    ey_n, ex_n : int
        Extended grid shape: ``2 oy + 1`` rows, ``ox + oy + 1`` columns (given, not
        derived from ``oy, ox`` in the kernel: derived, LLVM compiles the gathers ~2%
        slower).
    coeffs : float64 (POLY_TERMS, w)
        Polynomial coefficients of the interpolation kernel (highest power first).
    rot_psf : complex64 (R, Np // 2 + 1, Np)
        Half planes (transposed: kx first) of the PSFs rotated for an off-lattice fixnoise
        (:func:`engine_fourier._rotated_psf_half`); object ``i`` reads
        ``rot_psf[rot_psf_index[i]]`` (-1: none, the noise path is on the lattice or absent).
    rot_psf_index : int64 (N,)
    pass_coeffs : float64 (POLY_TERMS, w)
        The kernel of the rotated PSF's 1-d passes (a larger beta: ``PASS_BETA``).
    """

    img: np.ndarray
    noise: np.ndarray
    psf: np.ndarray
    psf_index: np.ndarray
    has_noise: bool
    oy: int
    ox: int
    ey_n: int
    ex_n: int
    coeffs: np.ndarray
    rot_psf: np.ndarray
    rot_psf_index: np.ndarray
    pass_coeffs: np.ndarray


class PointSets(NamedTuple):
    """Where the gathers read: the distinct sheared point sets ``q = M^T k``.

    Attributes
    ----------
    mt : float64 (N, S, 2, 2)
        Pixel-frame ``M^T`` of each object's point sets.
    img_out, noise_out : int64 (S,)
        Output type of the image path / noise path evaluated on each set (-1: none).
    img_set : int64 (ntypes,)
        The set whose image path makes each type.
    """

    mt: np.ndarray
    img_out: np.ndarray
    noise_out: np.ndarray
    img_set: np.ndarray


class Geometry(NamedTuple):
    """Per-object geometry: drawn range, PSF maxk and the fixnoise rotation.

    Attributes
    ----------
    half : int64 (N,)
        Drawn k range of each object in output grid steps (``nout // 2`` unless its maxk
        exceeds the Nyquist frequency); the drawn plane is wrapped onto the output grid
        as GalSim does (k-space aliasing = exact sampling in real space).
    same_geometry : bool (N,)
        Object ``i`` has the Jacobian and ``half`` of object ``i - 1``.
    jinv_t : float64 (N, 2, 2)
        ``J^-T``: pixel-frame k to sky-frame k (for the PSF maxk cut).
    maxk2 : float64 (N,)
        Squared sky-frame maxk of the PSF; the deconvolution is zero beyond it.
    rot_t : float64 (N, 2, 2)
        Pixel-frame ``Q^T`` of the rotated PSF of the noise path: ``E(q) = B(Q^T q)``.
    fused : bool (N,)
        Whether object i's ``Q`` is a lattice rotation, ``rot_index[i]`` (integer, output
        grid steps: the output point ``Q^T k``).
    rot_index : int64 (N, 2, 2)
    use_uhat : bool (N,)
        Object i's rotated PSF is off the pixel lattice, so that the interpolant's
        transform does not cancel in its noise path.
    rot_factors : float64 (N, 4)
        ``(a, b, s1, s2)`` of the off-lattice part of ``Q = V P``, ``V^T = [[1, 0], [a, 1]]
        diag(s1, 1) [[1, b], [0, 1]] diag(1, s2)`` (:func:`engine_fourier._rotation_factors`;
        P is applied to the PSF's pixels before its transform).
    """

    half: np.ndarray
    same_geometry: np.ndarray
    jinv_t: np.ndarray
    maxk2: np.ndarray
    rot_t: np.ndarray
    fused: np.ndarray
    rot_index: np.ndarray
    use_uhat: np.ndarray
    rot_factors: np.ndarray


class Drawing(NamedTuple):
    """The factors of every drawn value and how it lands on the output grid.

    Attributes
    ----------
    kern : complex128 (N, 2 H + 1, H + 1)
        Reconvolution kernel on the drawn half plane, rows ky = -H..H grid steps, with
        ``H = max(half)``; so are the phases.
    ph_img_x, ph_img_y, ph_n_x, ph_n_y : complex128 (N, S, H + 1) / (N, S, 2 H + 1)
        Separable phases (centring of image, PSF and output) of the two paths.
    uhat_table : float64 (nk,)
        Transform of the x interpolant, tabulated in ``|k|`` with spacing ``uhat_dk``
        (for the off-lattice noise path, ``use_uhat``).
    uhat_dk : float
    nyq_sum : bool
        Add the mirrored kx = -pi term to the Nyquist column (aliasing) instead of
        leaving the half-plane value alone.
    """

    kern: np.ndarray
    ph_img_x: np.ndarray
    ph_img_y: np.ndarray
    ph_n_x: np.ndarray
    ph_n_y: np.ndarray
    uhat_table: np.ndarray
    uhat_dk: float
    nyq_sum: bool


@nb.njit(cache=True, fastmath=_FAST, error_model="numpy")
def metacal_spectra(grids, sets, geometry, drawing, out, bad):
    """Metacal spectra of every object and type on the output half plane.

    Per object, first every set's points ``q = M^T k`` are gathered (image ``A``, noise
    ``C``, PSF ``B``; one gather reads all three), then each type's image path adds
    ``A conj(B) / |B|^2 K`` at its set and its noise path ``C conj(E) / |E|^2 K`` at the
    set of the opposite shear, E being the PSF rotated for fixnoise; both times the
    centring phases, zero beyond the PSF's maxk. When the rotation ``Q`` is a lattice
    rotation (``fused``), ``Q M(-g) = M(g) Q`` for a 90-degree ``Q``, so
    ``E(M(-g)^T k) = B(M(g)^T Q^T k)``: the PSF already gathered for the image path of
    the same type, read at the rotated output point ``Q^T k`` (on the grid; Hermitian
    symmetry for kx < 0). Otherwise ``E`` is a second gather at ``Q^T q`` with the
    interpolant ratio. Interpolation weights depend only on the Jacobian and the drawn
    range: they are reused from the previous object when ``same_geometry[i]`` (same
    values either way, so an object's output does not depend on its batch).

    Parameters
    ----------
    grids : Grids
        The transforms gathered from and the grid layout.
    sets : PointSets
        The sheared point sets and the types they feed.
    geometry : Geometry
        Per-object drawn range, PSF maxk and fixnoise rotation.
    drawing : Drawing
        Kernel, phases, interpolant table and the Nyquist option.
    out : complex64 (ntypes, N, nout, nout // 2 + 1)
        Accumulated spectra in FFT row order (rfft2 layout); must be zero on entry.
    bad : bool (N,)
        Set where a deconvolution hit a zero PSF transform.
    """
    img, noise, psf, psf_index = grids.img, grids.noise, grids.psf, grids.psf_index
    has_noise, oy, ox, coeffs = grids.has_noise, grids.oy, grids.ox, grids.coeffs
    ey_n, ex_n = grids.ey_n, grids.ex_n
    set_mt, set_img_out, set_noise_out, img_set = sets
    half, same_geometry, jinv_t, maxk2 = (geometry.half, geometry.same_geometry,
                                          geometry.jinv_t, geometry.maxk2)
    rot_t, fused, rot_index, use_uhat = (geometry.rot_t, geometry.fused, geometry.rot_index,
                                         geometry.use_uhat)
    kern, ph_img_x, ph_img_y, ph_n_x, ph_n_y = (drawing.kern, drawing.ph_img_x,
                                                drawing.ph_img_y, drawing.ph_n_x,
                                                drawing.ph_n_y)
    uhat_table, uhat_dk, nyq_sum = drawing.uhat_table, drawing.uhat_dk, drawing.nyq_sum
    npad = img.shape[1]
    nout = out.shape[2]
    dgrid = 2.0 * np.pi / npad
    nsets = set_mt.shape[1]
    w = coeffs.shape[1]
    hmax = kern.shape[2] - 1
    dk_out = 2.0 * np.pi / nout
    inv_d = 1.0 / dgrid
    rot_psf, rot_psf_index = grids.rot_psf, grids.rot_psf_index
    rot_factors = geometry.rot_factors
    gathered = has_noise & ~fused & (rot_psf_index < 0)  # fallback: a second gather
    grid = np.zeros((ey_n, ex_n, NLANE), np.float32)  # lanes 6, 7: rotated PSF or zero
    gflat = grid.reshape(-1)
    grs = np.uint64(ex_n * NLANE)
    span = 2 * (oy + ox) + 2
    wrap = np.empty(2 * span + 1, np.int64)  # v mod npad without integer division
    for v in range(-span, span + 1):
        wrap[v + span] = v % npad
    # gathered values of every set on the drawn half plane (8 lanes per point)
    vals = np.zeros((nsets, 2 * hmax + 1, hmax + 1, NLANE), np.float32)
    # axis-aligned sets (q_x from kx only, q_y from ky only): weights tabulated per
    # column and row, interpolated in two passes
    tab_x = np.empty((nsets, hmax + 1, w), np.float32)
    tab_y = np.empty((nsets, 2 * hmax + 1, w), np.float32)
    tab_x0 = np.empty((nsets, hmax + 1), np.int64)
    tab_y0 = np.empty((nsets, 2 * hmax + 1), np.int64)
    xrows = np.empty((ey_n, hmax + 1, NLANE), np.float32)
    # other sets: weights per point, in row tables
    rx0 = np.empty((nsets, 2 * hmax + 1, hmax + 1), np.int32)  # int32: see _row_weights
    ry0 = np.empty((nsets, 2 * hmax + 1, hmax + 1), np.int32)
    rfrac = np.empty(hmax + 1)
    rwx = np.empty((nsets, 2 * hmax + 1, w, hmax + 1), np.float32)
    rwy = np.empty((nsets, 2 * hmax + 1, w, hmax + 1), np.float32)
    # off-lattice noise path: the interpolant ratio, tabulated per row like the sets'
    # weights (it depends on the geometry only); for the fallback of pixels too skewed
    # for the rotated PSF's passes, the weights of its second gather too
    uratio = np.ones((nsets, 2 * hmax + 1, hmax + 1))
    nfb = 2 * hmax + 1 if gathered.any() else 1
    ex0 = np.empty((nsets, nfb, hmax + 1), np.int64)
    ey0 = np.empty((nsets, nfb, hmax + 1), np.int64)
    efx = np.empty(hmax + 1)
    efy = np.empty(hmax + 1)
    ewx = np.empty((nsets, nfb, w, hmax + 1), np.float32)
    ewy = np.empty((nsets, nfb, w, hmax + 1), np.float32)
    pgrid = np.zeros((ey_n if gathered.any() else 1, 2 * ex_n), np.float32)
    # per set and row: the columns inside the PSF maxk circle
    rlo = np.zeros((nsets, 2 * hmax + 1), np.int64)
    rhi = np.zeros((nsets, 2 * hmax + 1), np.int64)
    ujtab = np.empty((4, hmax + 1), np.int32)
    uftab = np.empty((4, hmax + 1))
    uvtab = np.empty((4, hmax + 1))
    for i in range(half.shape[0]):
        _extend(img[i], noise[i] if has_noise else img[i], psf[psf_index[i]], has_noise,
                npad, oy, ox, wrap, span, grid)
        j = rot_psf_index[i]
        if j >= 0 and (i == 0 or j != rot_psf_index[i - 1]):  # else lanes 6, 7 hold it
            _rotated_psf_lanes(rot_psf[j], rot_factors[i], oy, ox, grids.pass_coeffs, grid)
        if gathered[i]:
            _psf_plane(grid, pgrid)
        h = half[i]
        new_weights = i == 0 or not same_geometry[i]
        # the per-point weights are needed inside the PSF maxk circle only (75% of the
        # points), but on whole rows when the lattice noise path reads rotated points or
        # the next object reuses them (its PSF, hence its circle, may differ)
        whole_rows = fused[i] or (i + 1 < half.shape[0] and same_geometry[i + 1])
        kmax2 = maxk2[i]
        # pass 1: gathers
        for s in range(nsets):
            if set_img_out[s] < 0 and (set_noise_out[s] < 0 or not has_noise):
                continue
            # the row ranges inside the PSF maxk circle, |J^-T M^T k| <= maxk, for both
            # passes (pass 2 reads these, so both see the same end points)
            _circle_rows(jinv_t[i], set_mt[i, s], kmax2, dk_out, h, hmax, rlo[s], rhi[s])
            # off-lattice noise path: ratio tables of whole rows (restricted to the maxk
            # circle like the weights, it measured slower: 0.018 ms/object)
            if new_weights and has_noise and set_noise_out[s] >= 0 and not fused[i]:
                for iy in range(hmax - h, hmax + h + 1):
                    ky = (iy - hmax) * dk_out
                    if gathered[i]:
                        _rot_row_weights(set_mt[i, s], rot_t[i], ky, 0, h, dk_out, inv_d,
                                         coeffs, ox, oy, ex0[s, iy], ey0[s, iy], efx, efy,
                                         ewx[s, iy], ewy[s, iy])
                    if use_uhat[i]:
                        _uhat_ratio_row(set_mt[i, s], rot_t[i], ky, 0, h, dk_out,
                                        uhat_table, uhat_dk, uratio[s, iy], ujtab, uftab,
                                        uvtab)
            ma, mb = set_mt[i, s, 0, 0], set_mt[i, s, 0, 1]
            mc, md = set_mt[i, s, 1, 0], set_mt[i, s, 1, 1]
            if mb == 0.0 and mc == 0.0:
                if new_weights:
                    for ix in range(hmax + 1):
                        tab_x0[s, ix] = _weights(ma * ix * dk_out * inv_d, coeffs,
                                                 tab_x[s, ix]) + ox
                    for iy in range(2 * hmax + 1):
                        tab_y0[s, iy] = _weights(md * (iy - hmax) * dk_out * inv_d, coeffs,
                                                 tab_y[s, iy]) + oy
                _two_pass(grid, h, hmax, tab_x[s], tab_y[s], tab_x0[s], tab_y0[s], xrows,
                          vals[s])
                continue
            for iy in range(hmax - h, hmax + h + 1):
                # only the points inside the maxk are read, unless the lattice noise
                # path reads this set at rotated points
                lo, hi = (0, h) if fused[i] else (rlo[s, iy], rhi[s, iy])
                if new_weights:
                    wlo, whi = (0, h) if whole_rows else (lo, hi)
                    ky = (iy - hmax) * dk_out
                    _row_weights(ma, mb, ky, wlo, whi, dk_out, inv_d, coeffs, np.int32(ox),
                                 rx0[s, iy], rfrac, rwx[s, iy])
                    _row_weights(mc, md, ky, wlo, whi, dk_out, inv_d, coeffs, np.int32(oy),
                                 ry0[s, iy], rfrac, rwy[s, iy])
                wx_row, wy_row, v_row = rwx[s, iy], rwy[s, iy], vals[s, iy]
                x0_row, y0_row = rx0[s, iy], ry0[s, iy]
                for ix in range(lo, hi + 1):
                    u = np.uint64(ix)
                    _gather8(gflat, grs, y0_row[u], x0_row[u], wx_row, wy_row, u, v_row[u])
        # pass 2: deconvolve, reconvolve, centre, accumulate
        for s in range(nsets):
            ti = set_img_out[s]
            tn = set_noise_out[s] if has_noise else -1
            if ti < 0 and tn < 0:
                continue
            se = img_set[tn] if tn >= 0 else 0
            for iy in range(hmax - h, hmax + h + 1):
                jy = iy - hmax
                ky = jy * dk_out
                # wrapped target of (kx, ky) and of its Hermitian mirror: rows -pi and +pi
                # both land on the Nyquist row (summed, as GalSim wraps)
                row = jy % nout
                mrow = (-jy) % nout
                lo, hi = rlo[s, iy], rhi[s, iy]
                if ti >= 0:
                    nbad = _image_path(vals[s], kern[i], ph_img_x[i, s], ph_img_y[i, s, iy],
                                       out[ti, i], iy, row, mrow, lo, hi, nout, nyq_sum)
                    if nbad:
                        bad[i] = True
                if tn < 0:
                    continue
                if fused[i]:
                    nbad = _noise_path_lattice(
                        vals[s], vals[se], rot_index[i], kern[i], ph_n_x[i, s],
                        ph_n_y[i, s, iy], out[tn, i], iy, jy, hmax, row, mrow, lo, hi, nout,
                        nyq_sum)
                else:
                    if gathered[i]:
                        _gather_rotated_row(vals[s, iy], pgrid, ex0[s, iy], ey0[s, iy],
                                            ewx[s, iy], ewy[s, iy], lo, hi)
                    nbad = _noise_path_offlattice(
                        vals[s], uratio[s, iy], use_uhat[i], kern[i], ph_n_x[i, s],
                        ph_n_y[i, s, iy], out[tn, i], iy, row, mrow, lo, hi, nout, nyq_sum)
                if nbad:
                    bad[i] = True


metacal_spectra = _compile_with_slp(metacal_spectra)


@nb.njit(cache=True, inline="always")
def _circle_rows(jinv_t, mt, kmax2, dk, h, hmax, lo, hi):
    """Per output row ``iy``: the columns ``lo[iy]..hi[iy]`` inside the PSF maxk circle.

    ``|J^-T M^T k|^2 = p00 kx^2 + 2 p01 kx ky + p11 ky^2 <= kmax2`` for the set ``M^T``
    (``lo > hi``: none), rows ``hmax - h .. hmax + h``.
    """
    a00 = jinv_t[0, 0] * mt[0, 0] + jinv_t[0, 1] * mt[1, 0]
    a01 = jinv_t[0, 0] * mt[0, 1] + jinv_t[0, 1] * mt[1, 1]
    a10 = jinv_t[1, 0] * mt[0, 0] + jinv_t[1, 1] * mt[1, 0]
    a11 = jinv_t[1, 0] * mt[0, 1] + jinv_t[1, 1] * mt[1, 1]
    p00 = a00 * a00 + a10 * a10
    p01 = a00 * a01 + a10 * a11
    p11 = a01 * a01 + a11 * a11
    for iy in range(hmax - h, hmax + h + 1):
        ky = (iy - hmax) * dk
        lo[iy], hi[iy] = _inside(p00, p01 * ky, p11 * ky * ky - kmax2, dk, h)


@nb.njit(cache=True, inline="always")
def _inside(c2, c1, c0, dk, h):
    """Columns ``ix`` in [0, h] with ``c2 kx^2 + 2 c1 kx + c0 <= 0`` (``kx = ix dk``).

    The PSF maxk cut on one output row (an interval: ``c2 > 0``); ``lo > hi`` if none.
    """
    disc = c1 * c1 - c2 * c0
    if disc < 0.0:
        return 1, 0
    r = np.sqrt(disc)
    k_lo = (-c1 - r) / c2
    k_hi = (-c1 + r) / c2
    lo = max(int(np.ceil(k_lo / dk)), 0)
    hi = min(int(np.floor(k_hi / dk)), h)
    # the roots are rounded: settle the end points with the exact test
    while lo <= hi and (c2 * (lo * dk) + 2.0 * c1) * (lo * dk) + c0 > 0.0:
        lo += 1
    while lo > 0 and (c2 * ((lo - 1) * dk) + 2.0 * c1) * ((lo - 1) * dk) + c0 <= 0.0:
        lo -= 1
    while hi >= lo and (c2 * (hi * dk) + 2.0 * c1) * (hi * dk) + c0 > 0.0:
        hi -= 1
    while hi < h and (c2 * ((hi + 1) * dk) + 2.0 * c1) * ((hi + 1) * dk) + c0 <= 0.0:
        hi += 1
    return lo, hi


@nb.njit(cache=True, inline="always")
def _path_value(ar, ai, br, bi, k, x, y):
    """``A conj(B) / |B|^2 K x y`` in real arithmetic, and ``|B|^2`` (0: B vanished).

    The deconvolved, reconvolved and centred value of one path at one point (image
    path: image and PSF; noise path: noise and rotated PSF).
    """
    ar = np.float64(ar)
    ai = np.float64(ai)
    br = np.float64(br)
    bi = np.float64(bi)
    den = br * br + bi * bi
    inv = 1.0 / den
    dr = (br * k.real + bi * k.imag) * inv
    di = (br * k.imag - bi * k.real) * inv
    tr = ar * dr - ai * di
    tm = ar * di + ai * dr
    ur = tr * x.real - tm * x.imag
    ui = tr * x.imag + tm * x.real
    return complex(ur * y.real - ui * y.imag, ur * y.imag + ui * y.real), den


@nb.njit(cache=True, inline="always")
def _image_path(vals, kern, phx, phy, out, iy, row, mrow, lo, hi, nout, nyq_sum):
    """``A conj(B) / |B|^2 K`` times the phases on one row; returns how many B were 0.

    Columns below Nyquist are a branch-free loop (plain stores into the row);
    the Nyquist and beyond-Nyquist columns wrap as in :func:`_put`.
    """
    nbad = 0
    top = min(hi, nout // 2 - 1)
    uy = np.uint64(iy)
    ur = np.uint64(row)
    for ix in range(lo, top + 1):
        u = np.uint64(ix)
        z, den = _path_value(vals[uy, u, np.uint64(0)], vals[uy, u, np.uint64(1)],
                             vals[uy, u, np.uint64(4)], vals[uy, u, np.uint64(5)], kern[uy, u],
                             phx[u], phy)
        nbad += den == 0.0
        out[ur, u] += z
    for ix in range(max(lo, top + 1), hi + 1):
        z, den = _path_value(vals[iy, ix, 0], vals[iy, ix, 1], vals[iy, ix, 4],
                             vals[iy, ix, 5], kern[iy, ix], phx[ix], phy)
        if den == 0.0:
            nbad += 1
            continue
        _put_row(out, row, mrow, ix, nout, nyq_sum, z)
    return nbad


@nb.njit(cache=True, inline="always")
def _noise_path_lattice(vals, vals_e, rot, kern, phx, phy, out, iy, jy, hmax, row, mrow, lo,
                        hi, nout, nyq_sum):
    """``C conj(E) / |E|^2 K`` on one row, E read from the image set at ``Q^T k``."""
    nbad = 0
    top = min(hi, nout // 2 - 1)
    for ix in range(lo, hi + 1):
        ex = rot[0, 0] * ix + rot[0, 1] * jy
        ey = rot[1, 0] * ix + rot[1, 1] * jy
        if ex >= 0:
            er = vals_e[ey + hmax, ex, 4]
            ei = vals_e[ey + hmax, ex, 5]
        else:  # Hermitian symmetry: E(-p) = conj(E(p))
            er = vals_e[hmax - ey, -ex, 4]
            ei = -vals_e[hmax - ey, -ex, 5]
        u = np.uint64(ix)
        uy = np.uint64(iy)
        z, den = _path_value(vals[uy, u, np.uint64(2)], vals[uy, u, np.uint64(3)], er, ei,
                             kern[uy, u], phx[u], phy)
        nbad += den == 0.0
        if ix <= top:
            out[np.uint64(row), u] += z
        elif den != 0.0:
            _put_row(out, row, mrow, ix, nout, nyq_sum, z)
    return nbad


@nb.njit(cache=True, inline="always")
def _noise_path_offlattice(vals, uratio, use_uhat, kern, phx, phy, out, iy, row, mrow, lo, hi,
                           nout, nyq_sum):
    """``C conj(E) / |E|^2 K`` on one row, ``E = B(Q^T q)`` in lanes 6, 7 of the set's
    values (gathered with the set from the rotated PSF's grid, :func:`_rotated_psf_lanes`,
    or by :func:`_gather_rotated_row`), times the interpolant ratio ``uratio`` (NaN:
    vanishing denominator) where ``use_uhat``.

    Like :func:`_image_path`: a branch-free loop below Nyquist (a vanishing ``E`` or
    ratio is counted, and the object is zeroed by the caller), then the wrapping columns.
    """
    nbad = 0
    top = min(hi, nout // 2 - 1)
    uy = np.uint64(iy)
    ur = np.uint64(row)
    for ix in range(lo, top + 1):
        u = np.uint64(ix)
        z, den = _path_value(vals[uy, u, np.uint64(2)], vals[uy, u, np.uint64(3)],
                             vals[uy, u, np.uint64(6)], vals[uy, u, np.uint64(7)],
                             kern[uy, u], phx[u], phy)
        nbad += den == 0.0
        if use_uhat:
            ratio = uratio[u]
            nbad += ratio != ratio
            z *= ratio
        out[ur, u] += z
    for ix in range(max(lo, top + 1), hi + 1):
        z, den = _path_value(vals[iy, ix, 2], vals[iy, ix, 3], vals[iy, ix, 6],
                             vals[iy, ix, 7], kern[iy, ix], phx[ix], phy)
        if den == 0.0:
            nbad += 1
            continue
        if use_uhat:
            ratio = uratio[ix]
            if ratio != ratio:
                nbad += 1
                continue
            z *= ratio
        _put_row(out, row, mrow, ix, nout, nyq_sum, z)
    return nbad


@nb.njit(cache=True, inline="always")
def _psf_plane(grid, pg):
    """Lanes 4, 5 (the PSF) of the interleaved grid as one contiguous (re, im) plane, for
    the PSF-only gather (a 6 x 6 window is then 6 runs of 12 floats, not 36 pairs
    strided by the 8-float nodes)."""
    for ey in range(grid.shape[0]):
        for ex in range(grid.shape[1]):
            pg[ey, 2 * ex] = grid[ey, ex, 4]
            pg[ey, 2 * ex + 1] = grid[ey, ex, 5]


@nb.njit(cache=True, inline="always")
def _gather_psf(g, y0, x0, wxt, wyt, ix):
    """The PSF alone at point ``ix`` of a row table, from the contiguous PSF plane ``g``
    (``(ey_n, 2 ex_n)`` float32, re and im adjacent: :func:`_psf_plane`); the sums of
    the former lanes-4, 5 gather in the same order."""
    w = KERNEL_WIDTH
    a0 = a1 = np.float32(0.0)
    b = np.uint64(2) * np.uint64(x0)
    for r in range(w):
        s0 = s1 = np.float32(0.0)
        yy = np.uint64(y0) + np.uint64(r)
        for c in range(w):
            wc = wxt[np.uint64(c), ix]
            s0 += wc * g[yy, b + np.uint64(2 * c)]
            s1 += wc * g[yy, b + np.uint64(2 * c + 1)]
        wr = wyt[np.uint64(r), ix]
        a0 += wr * s0
        a1 += wr * s1
    return complex(a0, a1)


@nb.njit(cache=True, inline="always")
def _gather_rotated_row(vals, grid, ex0, ey0, ewx, ewy, lo, hi):
    """``E = B(Q^T q)`` by a second, PSF-only gather into lanes 6, 7 of one row of a set's
    values, where the rotated PSF's passes cannot serve (a strongly skewed pixel): the
    row's weight tables ``ex0``, ``ey0``, ``ewx``, ``ewy``; then
    :func:`_noise_path_offlattice` reads it as it reads the passes' lanes."""
    for ix in range(lo, hi + 1):
        e = _gather_psf(grid, ey0[ix], ex0[ix], ewx, ewy, ix)
        vals[ix, 6] = e.real
        vals[ix, 7] = e.imag


@nb.njit(cache=True, inline="always")
def _line_weights(start, step, n, coeffs, first, wts):
    """Kernel weights at ``t = step (start + l)`` for ``l < n`` (``start`` an integer
    node index: t depends on the node alone, not on where the range begins, so an
    object's values do not depend on its batch): ``first[l]``, the first node, and
    ``wts[tap, l]`` (:func:`_horner_rows`)."""
    w = KERNEL_WIDTH
    frac = np.empty(n)
    for ll in range(n):
        t = step * float(start + ll)
        j = np.ceil(t - 0.5 * w)
        frac[ll] = t - j - 0.5 * w + 0.5
        first[ll] = int(j)
    _horner_rows(frac, 0, n - 1, coeffs, wts)


@nb.njit(cache=True, inline="always")
def _pass_rows(src, first, wts, dst):
    """``dst[r, :] = sum_t wts[t, r] src[first[r] + t, :]``: rows from rows, one
    weight set per output row (float32, re and im interleaved; vectorised along the row).

    The taps are summed in a register in tap order (each output value is stored once
    instead of read and written back per tap: the same sums, 1.4-2.2x faster alone)."""
    n = dst.shape[1]
    for r in range(dst.shape[0]):
        r0 = np.uint64(first[r])
        ur = np.uint64(r)
        for j in range(n):
            uj = np.uint64(j)
            acc = np.float32(0.0)
            for t in range(KERNEL_WIDTH):
                acc += wts[t, r] * src[r0 + np.uint64(t), uj]
            dst[ur, uj] = acc


@nb.njit(cache=True, inline="always")
def _pass_shift(src, off, wts, dst):
    """``dst[r, c] = sum_t wts[t, r] src[r, c + off[r] + t]``: every row shifted by its
    own ``off[r]`` nodes and interpolated with its own weights (float32 re/im pairs;
    summed in a register in tap order, as :func:`_pass_rows`)."""
    n = dst.shape[1]
    for r in range(dst.shape[0]):
        s0 = np.uint64(2 * off[r])
        ur = np.uint64(r)
        for j in range(n):
            p = s0 + np.uint64(j)
            acc = np.float32(0.0)
            for t in range(KERNEL_WIDTH):
                acc += wts[t, r] * src[ur, p + np.uint64(2 * t)]
            dst[ur, np.uint64(j)] = acc


@nb.njit(cache=True)
def rotated_psf_sources(psf, factors, npad, poly, poly_pass, out):
    """``out = psf / den``: the PSF stamps deapodised for the rotated PSF's passes.

    ``den`` is the kernel's transform (a polynomial in ``(z / npad)^2``, ``poly`` for the
    final gather, ``poly_pass`` for the passes) at the coordinate each pass of
    :func:`_rotated_psf_lanes` interpolates its sources along: ``y``, ``z1x = x + a y``,
    ``s1 z1x``, ``z2y = b s1 z1x + y``, and for the gather ``(s1 z1x, s2 z2y) = V x``;
    positions relative to pixel (ny//2, nx//2) (:func:`engine_fourier._rotated_psf_half`).
    Each polynomial runs over a whole row of pixels at once (it vectorises).
    """
    n, py, px = psf.shape
    z = np.empty((6, px))
    den = np.empty(px)
    u = np.empty(px)
    acc = np.empty(px)
    for i in range(n):
        a, b, s1, s2 = factors[i, 0], factors[i, 1], factors[i, 2], factors[i, 3]
        for r in range(py):
            y = float(r - py // 2)
            for c in range(px):
                z1x = (c - px // 2) + a * y
                zx = s1 * z1x
                z2y = b * zx + y
                z[0, c] = y
                z[1, c] = z1x
                z[2, c] = zx
                z[3, c] = z2y
                z[4, c] = zx
                z[5, c] = s2 * z2y
            den[:] = 1.0
            for f in range(6):
                _poly_row(z[f], npad, poly_pass if f < 4 else poly, den, u, acc)
            for c in range(px):
                out[i, r, c] = psf[i, r, c] / den[c]


@nb.njit(cache=True, inline="always")
def _poly_row(z, npad, poly, den, u, acc):
    """``den *= poly((z / npad)^2)`` along a row (Horner, the row innermost; ``u``,
    ``acc`` scratch of the row's length)."""
    n = z.shape[0]
    for c in range(n):
        u[c] = (z[c] / npad) ** 2
        acc[c] = poly[0]
    for k in range(1, poly.shape[0]):
        pk = poly[k]
        for c in range(n):
            acc[c] = acc[c] * u[c] + pk
    for c in range(n):
        den[c] *= acc[c]


@nb.njit(cache=True, inline="always")
def _transpose(a):
    """Contiguous transpose of a complex64 matrix, in 16 x 16 blocks."""
    n0, n1 = a.shape
    out = np.empty((n1, n0), a.dtype)
    for i0 in range(0, n0, 16):
        for j0 in range(0, n1, 16):
            for i in range(i0, min(i0 + 16, n0)):
                for j in range(j0, min(j0 + 16, n1)):
                    out[j, i] = a[i, j]
    return out


# inlined: compiled as a function of its own, its float32 bits depended on whether a
# process first compiled it from metacal_spectra or on its own (2.4e-7 apart)
@nb.njit(cache=True, inline="always")
def _rotated_psf_lanes(h0, factors, oy, ox, coeffs, grid):
    """Lanes 6, 7 of an extended grid: the grid of the PSF rotated for fixnoise.

    With ``Q = V P`` (:func:`engine_fourier._rotation_factors`; the lattice rotation P is
    already applied to the PSF's pixels), node ``m`` of the rotated PSF's grid is
    ``Ev(m) = H0(T1 Dx T2 Dy m)`` with ``T1 = [[1, 0], [a, 1]]``, ``Dx = diag(s1, 1)``,
    ``T2 = [[1, b], [0, 1]]``, ``Dy = diag(1, s2)``: four 1-d interpolations of the half
    plane ``h0`` (:func:`engine_fourier._rotated_psf_half`, deapodised for each), each
    with weights constant along its lines: every column shifted by ``a m_x``; columns
    mixed (scaling by ``s1``); every row shifted by ``b m_y``; rows mixed (``s2``). The
    first two run on the transpose, the last two on the rows, so that every pass is a set
    of contiguous single-precision axpys (:func:`_pass_shift`, :func:`_pass_rows`) and
    one transpose is needed. The 2-d gathers of the sets then return ``B(Q^T q)`` in
    lanes 6, 7 at their own points: the off-lattice noise path needs no gather of its own.
    ``grid`` is float32 ``(ey_n, ex_n, NLANE)`` with k = 0 at ``(oy, ox)``.
    """
    w = KERNEL_WIDTH
    a, b, s1, s2 = factors[0], factors[1], factors[2], factors[3]
    npad = h0.shape[1]
    nh = npad // 2
    ey_n, ex_n = grid.shape[0], grid.shape[1]
    ya, xa, xb = -oy, -ox, ex_n - 1 - ox
    ny4 = ey_n
    nx4 = ex_n
    # Dy: rows of Ev from rows of H2 at s2 n_y (s2 > 0: first nodes increase)
    i4 = np.empty(ny4, np.int64)
    w4 = np.empty((w, ny4), np.float32)
    _line_weights(ya, s2, ny4, coeffs, i4, w4)
    r2a = i4[0]
    nr = i4[ny4 - 1] + w - r2a  # rows of H2, H1', H1
    i4 -= r2a
    # T2: row r of H2 from row r of H1' at n_x + b n_y (one shift per row)
    o2 = np.empty(nr, np.int64)
    w2 = np.empty((w, nr), np.float32)
    _line_weights(r2a, b, nr, coeffs, o2, w2)
    c1a = xa + o2.min()  # columns of H1'
    nc1 = xb + o2.max() + w - c1a
    o2 -= o2.min()
    # Dx: columns of H1' from columns of H1 at s1 n_x (s1 > 0)
    i3 = np.empty(nc1, np.int64)
    w3 = np.empty((w, nc1), np.float32)
    _line_weights(c1a, s1, nc1, coeffs, i3, w3)
    c0a = i3[0]  # columns of H1, H0
    nc0 = i3[nc1 - 1] + w - c0a
    i3 -= c0a
    # T1: column c of H1 from column c of H0 at n_y + a n_x (one shift per column)
    o1 = np.empty(nc0, np.int64)
    w1 = np.empty((w, nc0), np.float32)
    _line_weights(c0a, a, nc0, coeffs, o1, w1)
    r0a = r2a + o1.min()
    nr0 = r2a + nr - 1 + o1.max() + w - r0a
    o1 -= o1.min()
    # H0 (periodic, from the Hermitian half plane h0t, stored by kx), by column: runs of
    # a column of h0t, reversed and conjugated for kx < 0
    ridx = np.empty(nr0, np.int64)
    rmir = np.empty(nr0, np.int64)
    for r in range(nr0):
        ridx[r] = (r0a + r) % npad
        rmir[r] = (-(r0a + r)) % npad
    h0t = np.empty((nc0, nr0), np.complex64)
    for c in range(nc0):
        t = (c0a + c) % npad
        if t <= nh:
            src = h0[t]
            for r in range(nr0):
                h0t[c, r] = src[ridx[r]]
        else:
            src = h0[npad - t]
            for r in range(nr0):
                h0t[c, r] = src[rmir[r]].conjugate()
    h1t = np.empty((nc0, nr), np.complex64)
    _pass_shift(h0t.view(np.float32), o1, w1, h1t.view(np.float32))
    h1pt = np.empty((nc1, nr), np.complex64)
    _pass_rows(h1t.view(np.float32), i3, w3, h1pt.view(np.float32))
    h1p = _transpose(h1pt)
    h2 = np.empty((nr, nx4), np.complex64)
    _pass_shift(h1p.view(np.float32), o2, w2, h2.view(np.float32))
    ev = np.empty((ny4, nx4), np.complex64)
    _pass_rows(h2.view(np.float32), i4, w4, ev.view(np.float32))
    for ey in range(ey_n):
        for ex in range(ex_n):
            grid[ey, ex, 6] = ev[ey, ex].real
            grid[ey, ex, 7] = ev[ey, ex].imag


@nb.njit(cache=True, inline="always")
def _extend(img, noise, psf, has_noise, npad, oy, ox, wrap, span, out):
    """One object's interleaved, periodically extended full k planes (float32).

    ``out[e_y, e_x, 2 ch:2 ch + 2]`` is channel ``ch`` (re, im) at ``m = (e_x - ox,
    e_y - oy)``: image, noise (zero unless ``has_noise``) and PSF. The inputs are rfft2
    half planes; the negative-kx half comes from Hermitian symmetry. ``wrap[v + span]``
    is ``v mod npad``.
    """
    nh = npad // 2
    ex_n = out.shape[1]
    for ey in range(out.shape[0]):
        uey = np.uint64(ey)
        ty = wrap[np.uint64(ey - oy + span)]
        uty = np.uint64(ty)
        utm = np.uint64(wrap[np.uint64(span - ty)])  # the mirrored row
        # the row in runs of one source direction (no branch per node): columns with
        # tx <= nh read the half plane directly, the others its Hermitian mirror
        ex = 0
        while ex < ex_n:
            tx = wrap[np.uint64(ex - ox + span)]
            if tx <= nh:
                run = min(ex_n - ex, nh - tx + 1)
                for k in range(run):
                    ue = np.uint64(ex + k)
                    ux = np.uint64(tx + k)
                    _put_node(out, uey, ue, img[uty, ux], noise[uty, ux], psf[uty, ux],
                              has_noise)
            else:
                run = min(ex_n - ex, npad - tx)
                for k in range(run):
                    ue = np.uint64(ex + k)
                    ux = np.uint64(npad - tx - k)
                    _put_node(out, uey, ue, img[utm, ux].conjugate(),
                              noise[utm, ux].conjugate(), psf[utm, ux].conjugate(), has_noise)
            ex += run


@nb.njit(cache=True, inline="always")
def _put_node(out, uey, uex, zi, zn, zp, has_noise):
    """Node ``(uey, uex)`` of an extended grid: image, noise (zero unless ``has_noise``)
    and PSF values, re and im interleaved (lanes 0-5)."""
    out[uey, uex, np.uint64(0)] = zi.real
    out[uey, uex, np.uint64(1)] = zi.imag
    if has_noise:
        out[uey, uex, np.uint64(2)] = zn.real
        out[uey, uex, np.uint64(3)] = zn.imag
    else:
        out[uey, uex, np.uint64(2)] = 0.0
        out[uey, uex, np.uint64(3)] = 0.0
    out[uey, uex, np.uint64(4)] = zp.real
    out[uey, uex, np.uint64(5)] = zp.imag
