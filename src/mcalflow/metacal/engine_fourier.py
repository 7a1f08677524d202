"""The batched Fourier engine: every metacal type from one transform per image.

The :class:`~mcalflow.metacal.engine.Engine` contract, with the semantics of
:func:`mcalflow.metacal.engine_galsim.metacal_galsim` (Lanczos-15 interpolated image and
PSF, deconvolve, shear about the object centre in the sky frame, reconvolve, sample the
pixel centres), computed for a whole batch with FFTs and a numba k-space gather instead
of per-object GalSim profiles.

Method (pixel frame x = column, y = row; ``J`` maps pixels to sky, ``k_pix = J^T k_sky``)
------------------------------------------------------------------------------------------
*The interpolant cancels.* A Lanczos-interpolated stamp ``a`` has the transform
``U(k) A(k)``, with ``A(k) = sum_j a_j exp(-i k.x_j)`` the exact discrete-time Fourier
transform (DTFT) of the pixel values and ``U`` the interpolant's transform. Image and PSF
share ``U``, so deconvolution needs only ``A / B`` (B: DTFT of the PSF stamp): no
interpolant, no approximation. A sky shear ``S`` is the pixel map ``M = J^-1 S J``
(det 1) and the sheared, deconvolved image has the transform ``A(M^T k) / B(M^T k)``.
Only the fixnoise path of a non-conformal WCS keeps a factor ``U(q) / U(Q^T q)`` (the
PSF rotated by ``Q = J^-1 R J`` is off the pixel lattice), taken from a table.

*DTFT at sheared points: a type-2 non-uniform FFT.* ``A`` is needed at ``q = M^T k``,
off the FFT grid. Each stamp is divided by the transform of an "exponential of
semicircle" kernel ``phi(z) = exp(beta (sqrt(1 - z^2) - 1))`` (deapodisation), zero-padded
to ``Np = PAD_FACTOR * stamp`` (96 for 48x48) and transformed once; then
``A(q) = sum_m phi(q/dk - m) A~_m`` over the ``w x w`` nearest grid nodes. This is exact
up to the aliases of the kernel's transform at ``x + Np``, which the 2x padding pushes
beyond the kernel's main lobe (Barnett et al. 2019, FINUFFT): measured against w = 8,
``KERNEL_WIDTH = 6`` leaves 6e-6 of the noise sigma in the metacal images and moves
noiseless m by 3e-5 (responses amplify image errors by 1/(2 step) = 50, so w = 5, with
6e-5, already biases m by 2.5e-4): below GalSim's own Quintic k interpolation (~1e-4
of sigma, +-3e-5 in m). The PSF stamp is half the image's
size, so it is oversampled ~4x and more accurate still (its transform is ~1e-4 at
Nyquist and is divided by). Weights are Horner polynomials fitted to ``phi`` (no
``exp`` in the loop; the chain is unrolled and vectorised over a row's points),
tabulated per row/column when a set is axis-aligned (such a set is interpolated in two
1-d passes, kx then ky: ~3x fewer operations; ``noshear`` is that case for every WCS,
its matrix being the identity exactly). One forward FFT per image, noise and PSF serves
every type. The three grids are interleaved so that one gather (an 8-float lane block
per tap, one SIMD vector: see :mod:`engine_fourier_nb`) serves the image and noise
paths of a set and their PSF. The PSF rotated by ``Q`` for fixnoise needs no gather of
its own when ``Q`` is a lattice rotation (square pixels): a 90-degree rotation negates
a shear, ``Q M(g) Q^T = M(-g)``, so ``B(Q^T M(-g)^T k) = B(M(g)^T Q^T k)``, the PSF
already gathered for the image path of the same type at the output point ``Q^T k`` (on
the output grid). Otherwise (a sheared WCS) the rotated PSF gets a grid of its own,
carried in the two free lanes of the interleaved grid so that the sets' gathers return it
at their own points: ``Q = V P`` with P a lattice rotation (applied to the PSF's pixels,
exactly) and ``V^T = [[1, 0], [a, 1]] diag(s1, 1) [[1, b], [0, 1]] diag(1, s2)`` near the
identity, whose four factors are 1-d interpolations with weights constant along their
lines (a separable shear decomposition: :func:`engine_fourier_nb._rotated_psf_lanes`);
the PSF's transform for it is double precision, so B keeps its relative precision where
it is small (1e-4 where B is 1e-6 of B(0), against 4e-3 from a float32 transform). A
pixel too skewed for the passes (aspect ratio ~2) falls back to a second, PSF-only
gather per point. The interpolant ratio is tabulated per row like the sets' weights.
Interpolation weights
depend only on the Jacobian and the drawn range and are reused between consecutive
objects that share them (simulations, coadd cells): the same values either way, so
batch composition does not change an object's bits. On a real WCS every object has its
own Jacobian and the tables are rebuilt per object (vectorised).

*Precision.* The forward transforms and the output spectra / inverse transforms are
single precision (complex64): rounding ~1e-7 relative, 2e-7 of the noise sigma in the
metacal images (4e-6 for ``symmetrize``), far below the kernel's 6e-6 and the 1/(2 step)
amplification in the responses. The gathers read and sum in single precision too (the
grids are what the float32 FFTs produced; sums of 36 positive weights add ~1e-7 relative);
weights are evaluated in double and stored in single, and the per-point arithmetic
(deconvolution, phases, kernel) is double.

*Output.* The reconvolved spectrum is built directly on the output FFT grid (``nout``
>= stamp + 8, the size GalSim picks for these stamps, so real-space folding is the same)
with the kernel applied analytically (Gaussian) or as the exact DTFT of the kernel image
times ``U`` (symmetrize). As in GalSim's ``drawImage``, the ky = +/-pi rows are summed
into the Nyquist row and the deconvolution is cut at the PSF's maxk (a circle in the sky
frame, see :func:`_psf_maxk`). Image and fixnoise paths are summed in k, so each type costs
one inverse real FFT. Object centres enter as separable phases.

Per-object failures (non-finite input, a PSF transform that vanishes) give ``ok=False``
and zero images; nothing raises for one object.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.fft as sfft

from mcalflow.config import TYPE_SHEARS, MetacalConfig
from mcalflow.metacal.engine_fourier_nb import (
    KERNEL_WIDTH,
    POLY_TERMS,
    Drawing,
    Geometry,
    Grids,
    PointSets,
    metacal_spectra,
    rotated_psf_sources,
)
from mcalflow.metacal.fixnoise import NOISE_PSF_ROTATION_DEG
from mcalflow.metacal.kernels import Kernels
from mcalflow.metacal.tables import cached_table
from mcalflow.stamps import StampBatch

#: zero-padding factor of the forward transforms (NUFFT oversampling)
PAD_FACTOR = 2.0
#: degree of the per-tap polynomial approximating the kernel (a constant of the kernels)
POLY_DEGREE = POLY_TERMS - 1
#: objects per chunk (bounds the memory of the transforms and spectra, ~10 MB at 64 on
#: 51x51 stamps); 64 measured 7% (sheared WCS) and 13% (axis-aligned) faster than 16,
#: as fast as 128 or 256. Results do not depend on it (bitwise)
CHUNK = 64
#: minimum output FFT size beyond the stamp (real-space folding margin)
OUT_MARGIN = 8
#: alias the kx = -pi term into the Nyquist column (GalSim's Hermitian wrap)
NYQUIST_SUM = False
#: ES kernel's beta / width for the 1-d passes of the off-lattice fixnoise PSF: their
#: sources (the PSF stamp) lie within a third of the grid, where a sharper kernel than
#: the gathers' (2.30) is more accurate: B(Q^T q) to 3.2e-6 of B(0) instead of 6.5e-6
#: (the gathers' own error with one 2-d gather is 2.2e-6)
PASS_BETA = 2.67
#: GalSim's InterpolatedImage padding and maxk threshold (for the PSF maxk emulation)
GALSIM_PAD = 4
MAXK_THRESHOLD = 1e-4
LANCZOS_N = 15


def metacal_fourier(
    batch: StampBatch,
    kernels: Kernels,
    config: MetacalConfig,
    noise: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Metacal images of a batch with batched FFTs, in chunks of :data:`CHUNK` objects.

    The :class:`~mcalflow.metacal.engine.Engine` contract (parameters and returns are
    documented there); ``ok`` is False where an object's input is not finite or a
    deconvolution hit a zero PSF transform.
    """
    image = np.asarray(batch.image, dtype=np.float64)
    n, ny, nx = image.shape
    out = np.empty((len(config.types), n, ny, nx))  # every chunk writes its slice
    ok = np.ones(n, dtype=bool)
    if n == 0:
        return out, ok
    psf = np.asarray(batch.psf, dtype=np.float64)
    jacobian = np.asarray(batch.jacobian, dtype=np.float64)
    centres = [np.asarray(c) for c in (batch.row0, batch.col0, batch.psf_row0, batch.psf_col0)]
    for start in range(0, n, CHUNK):
        sl = slice(start, min(start + CHUNK, n))
        o, k = _chunk(image[sl], psf[sl], jacobian[sl], *(c[sl] for c in centres),
                      kernels.subset(np.arange(n)[sl]), config.types, config.step,
                      None if noise is None else np.asarray(noise)[sl])
        out[:, sl] = o
        ok[sl] = k
    return out, ok


# ----------------------------------------------------------------------------- geometry
def _pixel_jacobian(jacobian: np.ndarray) -> np.ndarray:
    """(u, v) = J (x, y) with x = column, y = row, from the MEDS-order Jacobian."""
    return jacobian[:, :, ::-1].copy()


def _shear_matrix(g1: float, g2: float) -> np.ndarray:
    """GalSim's area-preserving shear matrix (reduced shear g)."""
    return np.array([[1 + g1, g2], [g2, 1 - g1]]) / np.sqrt(1 - g1 * g1 - g2 * g2)


def _set_matrix(jinv: np.ndarray, pjac: np.ndarray, g: tuple[float, float]) -> np.ndarray:
    """Pixel-frame ``M = J^-1 S(g) J`` of a point set, ``(N, 2, 2)``.

    The identity exactly for ``g = 0`` (``noshear``): ``J^-1 J`` in floating point has
    off-diagonal terms of ~1e-17 on a rotated WCS, which would send the set through the
    per-point gathers instead of the exact-to-rounding two-pass interpolation.
    """
    if g[0] == 0.0 and g[1] == 0.0:
        return np.broadcast_to(np.eye(2), jinv.shape).copy()
    return jinv @ _shear_matrix(*g)[None] @ pjac


def _rotation_matrix(deg: float) -> np.ndarray:
    th = np.deg2rad(deg)
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def _point_sets(types, step, has_noise):
    """Distinct shears to evaluate, with the type each one feeds in each path.

    The image path of type t is evaluated at ``M(g_t)^T k`` and its noise path at
    ``M(-g_t)^T k``; sets are shared (the noise path of 1p reuses the points of 1m).
    """
    shears, img_out, noise_out = [], [], []

    def index(g):
        for j, h in enumerate(shears):
            if abs(h[0] - g[0]) < 1e-15 and abs(h[1] - g[1]) < 1e-15:
                return j
        shears.append(g)
        img_out.append(-1)
        noise_out.append(-1)
        return len(shears) - 1

    for t_index, t in enumerate(types):
        s1, s2 = TYPE_SHEARS[t]
        g = (s1 * step, s2 * step)
        img_out[index(g)] = t_index
        if has_noise:
            noise_out[index((-g[0] + 0.0, -g[1] + 0.0))] = t_index
    return shears, np.array(img_out, np.int64), np.array(noise_out, np.int64)


def good_fft_size(n: int) -> int:
    """Smallest 2^k or 3 * 2^k >= n."""
    p = 1 << max(int(np.ceil(np.log2(max(n, 2)))), 1)
    return min(p, 3 * p // 4) if 3 * p // 4 >= n else p


def _even_fast_len(n: int) -> int:
    """Smallest even FFT-friendly size >= n."""
    m = sfft.next_fast_len(n, real=True)
    while m % 2:
        m = sfft.next_fast_len(m + 1, real=True)
    return m


# ------------------------------------------------------------------- interpolation kernel
@lru_cache(maxsize=8)
def _es_kernel(w: int, degree: int, beta: float | None = None) -> tuple[float, np.ndarray]:
    """beta and Horner coefficients ``(degree + 1, w)`` of the ES kernel of width ``w``."""
    beta = 2.30 * w if beta is None else beta
    x = np.cos(np.pi * (np.arange(64) + 0.5) / 64) * 0.5  # Chebyshev nodes on [-1/2, 1/2]
    coeffs = np.empty((w, degree + 1))
    for tap in range(w):
        z = (x + 0.5 * w - 0.5 - tap) / (0.5 * w)
        phi = _es(z, beta)
        coeffs[tap] = np.polynomial.polynomial.polyfit(x, phi, degree)[::-1]
    return beta, np.ascontiguousarray(coeffs.T)


def _es(z, beta):
    z = np.asarray(z, dtype=float)
    inside = np.abs(z) <= 1
    return np.where(inside, np.exp(beta * (np.sqrt(np.clip(1 - z * z, 0, None)) - 1)), 0.0)


@lru_cache(maxsize=2)
def _legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.polynomial.legendre.leggauss(n)


@lru_cache(maxsize=32)
def _deapodisation(size: int, w: int, beta: float, npad: int) -> np.ndarray:
    """``1 / phi_hat`` at the pixels of a stamp axis, relative to pixel ``size // 2``."""
    return 1.0 / _es_hat(np.arange(size) - size // 2, w, beta, npad)


def _es_hat(x: np.ndarray, w: int, beta: float, npad: int) -> np.ndarray:
    """Transform of the kernel (width w grid nodes of 2 pi / npad) at positions x (pixels)."""
    tau, wt = _legendre(200)
    tau = tau * 0.5 * w
    phi = _es(tau / (0.5 * w), beta) * wt * 0.5 * w
    return np.cos(2 * np.pi * np.outer(x, tau) / npad) @ phi


def load_tables() -> None:
    """Load the tables the engine needs once per process (GalSim's Lanczos transform:
    from the disk cache, else computed with GalSim), so that a warm-up or a worker's
    start pays for them rather than the first batch."""
    _uhat_table()


@lru_cache(maxsize=4)
def _uhat_table(dk: float = 1e-4) -> np.ndarray:
    """1-d transform of GalSim's Lanczos-15 interpolant (conserve_dc), tabulated in |k|;
    kept on disk (:mod:`mcalflow.metacal.tables`): GalSim is imported only to make it."""
    return cached_table(f"lanczos{LANCZOS_N}-kval-dk{dk:g}", lambda: _lanczos_kval(dk))


def _lanczos_kval(dk: float) -> np.ndarray:
    import galsim

    lz = galsim.Lanczos(LANCZOS_N)
    k = np.arange(0.0, lz.krange + 2 * dk, dk)
    return np.asarray(lz.kval(k), dtype=np.float64)


# -------------------------------------------------------------------------------- grids
def _forward(arr: np.ndarray, npad: int, w: int, beta: float) -> np.ndarray:
    """Deapodised, zero-padded rfft2 of stamps, positions relative to pixel (ny//2, nx//2)."""
    _, ay, ax = arr.shape
    deap = np.outer(_deapodisation(ay, w, beta, npad), _deapodisation(ax, w, beta, npad))
    return _padded_rfft2((arr * deap).astype(np.float32), npad)  # single from here on


def _padded_rfft2(src: np.ndarray, npad: int) -> np.ndarray:
    """rfft2 of stamps zero-padded to ``npad``, pixel (ny//2, nx//2) at the grid origin,
    in the precision of ``src`` (float32: complex64)."""
    n, ay, ax = src.shape
    ry, rx = ay // 2, ax // 2
    # the kx pass only over the stamp's rows
    rows = np.zeros((n, ay, npad), src.dtype)
    rows[:, :, : ax - rx] = src[:, :, rx:]
    rows[:, :, npad - rx:] = src[:, :, :rx]
    half = sfft.rfft(rows, axis=2, workers=1)
    pad = np.zeros((n, npad, npad // 2 + 1), dtype=half.dtype)
    pad[:, : ay - ry] = half[:, ry:]
    pad[:, npad - ry:] = half[:, :ry]
    return sfft.fft(pad, axis=1, workers=1, overwrite_x=True)


#: the lattice rotations (pixel frame), candidates for the lattice part P of Q = V P
_LATTICE_ROTATIONS = np.array([[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]],
                               [[0, 1], [-1, 0]]], dtype=np.int64)


def _rotation_factors(rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split the fixnoise rotations ``Q`` (N, 2, 2) into ``V P``, P a lattice rotation and
    ``V^T = [[1, 0], [a, 1]] diag(s1, 1) [[1, b], [0, 1]] diag(1, s2)``.

    P (applied to the PSF's pixels: exact) is the lattice rotation whose ``V = Q P^T``
    has the largest ``V[0, 0]``, so that ``s1 = V[0, 0] > 0`` and ``s2 = 1 / s1 > 0``
    (both near 1 on a mildly sheared WCS, where V is near the identity). Returns the
    index of P in :data:`_LATTICE_ROTATIONS` (N,) and (a, b, s1, s2) (N, 4).
    """
    # (Q P^T)[0, 0] for P = I, R90, R180, R270: Q00, -Q01, -Q00, Q01
    k = np.argmax(np.stack([rot[:, 0, 0], -rot[:, 0, 1], -rot[:, 0, 0], rot[:, 0, 1]]),
                  axis=0)
    v = rot @ np.transpose(_LATTICE_ROTATIONS[k], (0, 2, 1)).astype(np.float64)
    s1 = v[:, 0, 0]
    a = v[:, 0, 1] / s1
    s2 = v[:, 1, 1] - a * v[:, 1, 0]
    b = v[:, 1, 0] / (s1 * s2)
    return k, np.stack([a, b, s1, s2], axis=1)


def _lattice_rotate(stamps: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Stamps rotated by the lattice rotations ``_LATTICE_ROTATIONS[k]`` about pixel
    (ny//2, nx//2), on an odd square grid with that pixel at its centre (exact: a
    permutation of the pixels)."""
    n, py, px = stamps.shape
    half = max(py // 2, px // 2, py - 1 - py // 2, px - 1 - px // 2)
    size = 2 * half + 1
    out = np.zeros((n, size, size))
    y, x = np.meshgrid(np.arange(py) - py // 2, np.arange(px) - px // 2, indexing="ij")
    for kk in np.unique(k):
        sel = np.flatnonzero(k == kk)
        p = _LATTICE_ROTATIONS[kk]
        xr = p[0, 0] * x + p[0, 1] * y  # x' = P x, pixel frame (x = column)
        yr = p[1, 0] * x + p[1, 1] * y
        out[sel[:, None, None], yr + half, xr + half] = stamps[sel]
    return out


@lru_cache(maxsize=8)
def _es_hat_poly(w: int, beta: float, degree: int = 12) -> np.ndarray:
    """Coefficients (highest power first) of ``phi_hat`` as a polynomial in ``nu^2``,
    ``nu = x / npad`` in [0, 1/2] (phi_hat depends on x / npad only): 1.5e-12 relative."""
    nu = np.linspace(0.0, 0.5, 4001)
    f = _es_hat(nu * 108, w, beta, 108)
    fit = np.polynomial.polynomial.Polynomial.fit(nu**2, f, degree, domain=[0, 0.25],
                                                   window=[0, 0.25])
    return fit.coef[::-1].copy()


def _passes_fit(factors: np.ndarray, py: int, px: int, npad: int) -> np.ndarray:
    """Per object: whether every pass of the rotated PSF reads its sources inside the
    kernel's window (and ``phi_hat``'s fit), ``|z| < 0.45 npad`` for the coordinates of
    :func:`engine_fourier_nb.rotated_psf_sources`, bounded over the stamp. False only for
    a strongly skewed pixel (aspect ratio ~2 and beyond on 25-pixel PSF stamps)."""
    a, b, s1, s2 = np.abs(factors).T
    r = 0.5 * np.hypot(py, px)
    z1 = (1 + a) * r
    z2 = b * s1 * z1 + r
    return np.maximum.reduce([z1, s1 * z1, z2, s2 * z2]) < 0.45 * npad


def _rotated_psf_half(psf: np.ndarray, factors: np.ndarray, npad: int, w: int,
                      beta: float, beta_pass: float) -> np.ndarray:
    """Half planes (transposed: ``(N, npad // 2 + 1, npad)``) whose four 1-d
    interpolations give the stamps ``psf`` (already rotated by the lattice part P of
    ``Q = V P``) rotated by ``V``.

    The rfft2 of the PSF stamps divided by the transform of the kernel at the coordinate
    each of the four passes of :func:`engine_fourier_nb._rotated_psf_lanes` (kernel
    ``beta_pass``) and the final 2-d gather (``beta``) interpolate its sources along
    (:func:`engine_fourier_nb.rotated_psf_sources`). Each pass then consumes its factor,
    so the gathers return ``B(Q^T q)`` of the stamp's pixels (positions relative to pixel
    (ny//2, nx//2)). The transform is double precision, rounded to single after it: every
    value keeps its relative precision, so B stays accurate where it is small (a float32
    transform leaves ~1e-8 of B(0) there: 4e-3 of B near the maxk of a Kolmogorov PSF).
    """
    src = np.empty(psf.shape)
    rotated_psf_sources(psf, np.asarray(factors, np.float64), npad,
                        _es_hat_poly(w, beta), _es_hat_poly(w, beta_pass), src)
    # transposed (kx first): the passes read columns of the half plane
    return np.ascontiguousarray(np.transpose(_padded_rfft2(src, npad), (0, 2, 1)),
                                dtype=np.complex64)


def _ring_maxk(arr: np.ndarray) -> np.ndarray:
    """Pixel-frame maxk of stamps as GalSim's InterpolatedImage computes it.

    The edge of the last square ring of the (``GALSIM_PAD`` x padded) DFT that still
    exceeds ``MAXK_THRESHOLD`` of the flux, one grid step out. GalSim cuts the
    deconvolution there and draws out to the smallest maxk of a convolution.
    """
    n, py, px = arr.shape
    npad = good_fft_size(GALSIM_PAD * max(py, px))
    full = (npad // 2 + 1) * 2 * np.pi / npad
    out = np.full(n, full)
    # usual case first: the outermost ring (kx = pi or ky = pi) is above threshold
    flux = np.maximum(np.abs(arr.sum(axis=(1, 2))), 1e-300)
    sx = (-1.0) ** np.arange(px)
    sy = (-1.0) ** np.arange(py)
    col = np.abs(sfft.fft(arr @ sx, n=npad, axis=1, workers=1)).max(axis=1)
    row = np.abs(sfft.fft(np.einsum("nyx,y->nx", arr, sy), n=npad, axis=1, workers=1)).max(axis=1)
    rest = np.flatnonzero(np.maximum(col, row) / flux <= MAXK_THRESHOLD)
    if len(rest) == 0:
        return out
    out[rest] = _ring_maxk_full(arr[rest], npad)
    return out


def _ring_maxk_full(arr: np.ndarray, npad: int) -> np.ndarray:
    n = arr.shape[0]
    amp = np.abs(sfft.rfft2(arr, s=(npad, npad), workers=1))
    amp /= np.maximum(np.abs(arr.sum(axis=(1, 2))), 1e-300)[:, None, None]
    fy = np.abs(np.fft.fftfreq(npad) * npad)
    fx = np.arange(npad // 2 + 1)
    ring = np.maximum(fy[:, None], fx[None, :]).astype(np.int64).ravel()
    # the outermost ring holding any value above the threshold (0 if none)
    last = np.where(amp.reshape(n, -1) > MAXK_THRESHOLD, ring[None, :], 0).max(axis=1)
    return (last + 1) * 2 * np.pi / npad


def _singular_values(pjac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.linalg.svd(pjac, compute_uv=False)
    return s[:, -1], s[:, 0]


def _kernel_maxk(kernels: Kernels, smax: np.ndarray) -> np.ndarray:
    """Sky-frame maxk of the kernels (GalSim's: analytic Gaussian, or ring maxk)."""
    if kernels.image is None:
        sigma = np.where(np.isfinite(kernels.sigma) & (kernels.sigma > 0), kernels.sigma, 1.0)
        return np.sqrt(-2 * np.log(MAXK_THRESHOLD)) / sigma
    img = np.where(np.isfinite(kernels.image), kernels.image, 0.0)
    return _ring_maxk(img) / smax


# -------------------------------------------------------------------------------- chunk
def _chunk(image, psf, jacobian, row0, col0, psf_row0, psf_col0, kernels, types, step, noise):
    """The images and ``ok`` of one chunk (:func:`metacal_fourier`'s arrays, sliced)."""
    n, ny, nx = image.shape
    _, py, px = psf.shape
    w = KERNEL_WIDTH
    beta, coeffs = _es_kernel(w, POLY_DEGREE)
    npad = _even_fast_len(int(np.ceil(PAD_FACTOR * max(ny, nx, py, px))))
    nout = good_fft_size(max(ny, nx) + OUT_MARGIN)
    dgrid = 2 * np.pi / npad

    ok = np.isfinite(image).all(axis=(1, 2)) & np.isfinite(psf).all(axis=(1, 2))
    ok &= np.isfinite(jacobian).all(axis=(1, 2)) & (np.abs(np.linalg.det(jacobian)) > 0)
    if noise is not None:
        ok &= np.isfinite(noise).all(axis=(1, 2))
    if kernels.image is None:
        ok &= np.isfinite(kernels.sigma) & (kernels.sigma > 0)
    else:
        ok &= np.isfinite(kernels.image).all(axis=(1, 2))
    # run the failing objects on harmless placeholders, then zero them
    safe = ~ok
    if safe.any():  # copies only when there is something to replace
        jacobian = np.where(safe[:, None, None], np.eye(2)[None], jacobian)
        image = np.where(safe[:, None, None], 0.0, image)
        psf = np.where(safe[:, None, None], 1.0 / (py * px), psf)
        if noise is not None:
            noise = np.where(safe[:, None, None], 0.0, noise)
    pjac = _pixel_jacobian(jacobian)

    jinv = np.linalg.inv(pjac)
    jinv_t = np.transpose(jinv, (0, 2, 1)).copy()
    rot = jinv @ _rotation_matrix(NOISE_PSF_ROTATION_DEG)[None] @ pjac
    rot_t = np.transpose(rot, (0, 2, 1)).copy()
    shears, img_out, noise_out = _point_sets(types, step, noise is not None)
    mats = np.stack([_set_matrix(jinv, pjac, g) for g in shears], axis=1)
    set_mt = np.transpose(mats, (0, 1, 3, 2)).copy()


    img_half = _forward(image, npad, w, beta)
    # PSF work once per distinct PSF image (bitwise the same as per object)
    psf_first, psf_index = _unique_stamps(psf)
    psf_half = _forward(psf[psf_first], npad, w, beta)
    noise_half = None if noise is None else _forward(noise, npad, w, beta)

    # drawn k range: the output band, or up to the convolution's maxk when that exceeds
    # Nyquist (GalSim then draws further out and wraps, i.e. aliases, the k image)
    maxk_psf_pix = _ring_maxk(psf[psf_first])[psf_index]
    smin, smax = _singular_values(pjac)
    maxk_psf = maxk_psf_pix / smax  # sky frame: GalSim's Deconvolve cut
    maxk_img = np.pi * (1 + 2 / good_fft_size(GALSIM_PAD * max(ny, nx))) / smax
    maxk_draw = np.minimum(np.minimum(maxk_img, maxk_psf), _kernel_maxk(kernels, smax)) * smax
    dk_out = 2 * np.pi / nout
    half = np.where(maxk_draw < np.pi, nout // 2,
                    np.ceil(maxk_draw / dk_out - 1e-9)).astype(np.int64)
    half = np.maximum(half, nout // 2)
    hmax = int(half.max())

    conformal = _is_conformal_rotation(rot)  # per object: batch mates must not matter
    fused = conformal & (noise is not None)
    # reach of every gather in grid nodes, for the extended grids; the drawn half plane
    # has kx >= 0, so few negative-kx nodes are needed
    kreach = hmax * dk_out
    reach = np.abs(set_mt).sum(axis=3).max() * kreach
    oy = int(np.ceil(reach / dgrid)) + w // 2 + 2
    rot_int = np.where(fused[:, None, None], np.round(rot_t), 0).astype(np.int64)
    # off-lattice fixnoise: the rotated PSF's own grid (lanes 6, 7 of the gathers), once
    # per distinct PSF and rotation; a pixel too skewed for its passes (their sources
    # must stay inside the kernel's window) falls back to a second gather per point
    lattice, factors = _rotation_factors(rot)
    pass_beta, pass_coeffs = _es_kernel(w, POLY_DEGREE, PASS_BETA * w)
    rot_psf_index = np.full(n, -1, np.int64)
    rotated = np.flatnonzero(~fused & _passes_fit(factors, py, px, npad)) \
        if noise is not None else np.zeros(0, np.int64)
    if len(rotated):
        # one grid per distinct (PSF, rotation)
        first, rot_psf_index[rotated] = _unique_stamps(np.concatenate(
            [psf_index[rotated, None].astype(np.float64), rot[rotated].reshape(-1, 4)], axis=1))
        first = rotated[first]
        rot_half = _rotated_psf_half(_lattice_rotate(psf[first], lattice[first]),
                                     factors[first], npad, w, beta, pass_beta)
    else:
        rot_half = np.zeros((1, npad // 2 + 1, npad), np.complex64)
    # the drawn half plane has kx >= 0, so few negative-kx nodes are needed unless the
    # rotated PSF is gathered separately
    ox = oy
    if noise is None or len(rotated) + fused.sum() == n:
        neg = np.abs(set_mt[:, :, 0, 1]).max() * kreach
        ox = int(np.ceil(neg / dgrid)) + w // 2 + 2
    if noise is not None and len(rotated) + fused.sum() < n:  # the fallback reaches further
        reach = (np.abs(rot_t)[:, None] @ np.abs(set_mt)).sum(axis=3).max() * kreach
        oy = max(oy, int(np.ceil(reach / dgrid)) + w // 2 + 2)
        ox = oy

    # interpolation weights depend on the Jacobian and drawn range only: reused from the
    # previous object when those are bitwise equal
    same_geometry = np.zeros(n, dtype=bool)
    same_geometry[1:] = (pjac[1:] == pjac[:-1]).all(axis=(1, 2)) & (half[1:] == half[:-1])

    # separable phases: object centre, PSF centre (both relative to the grids' reference
    # pixels) and the output sampling at the pixel centres
    kx = np.arange(hmax + 1) * dk_out
    ky = np.arange(-hmax, hmax + 1) * dk_out
    xc = np.stack([col0, row0], axis=1)
    d_img = xc - np.array([nx // 2, ny // 2])
    d_psf = np.stack([psf_col0 - px // 2, psf_row0 - py // 2], axis=1)
    u_img = np.einsum("nsij,nj->nsi", mats, d_img - d_psf) - xc[:, None]
    d_rot = d_img - np.einsum("nij,nj->ni", rot, d_psf)
    u_n = np.einsum("nsij,nj->nsi", mats, d_rot) - xc[:, None]
    ph_img_x = np.exp(1j * u_img[..., 0:1] * kx)
    ph_img_y = np.exp(1j * u_img[..., 1:2] * ky)
    ph_n_x = np.exp(1j * u_n[..., 0:1] * kx)
    ph_n_y = np.exp(1j * u_n[..., 1:2] * ky)

    kern = _kernel_spectrum(kernels, pjac, jinv_t, kx, ky)
    table = _uhat_table()

    spec = np.zeros((len(types), n, nout, nout // 2 + 1), dtype=np.complex64)
    bad = np.zeros(n, dtype=bool)
    img_set = np.full(len(types), -1, np.int64)  # the set making each type's image path
    img_set[img_out[img_out >= 0]] = np.flatnonzero(img_out >= 0)
    metacal_spectra(
        Grids(img_half, img_half if noise_half is None else noise_half, psf_half, psf_index,
              noise is not None, oy, ox, 2 * oy + 1, ox + oy + 1, coeffs, rot_half,
              rot_psf_index, pass_coeffs),
        PointSets(set_mt, img_out, noise_out, img_set),
        Geometry(half, same_geometry, jinv_t, maxk_psf**2, rot_t, fused, rot_int, ~conformal,
                 factors),
        Drawing(kern, ph_img_x, ph_img_y, ph_n_x, ph_n_y, table, 1e-4, NYQUIST_SUM),
        spec, bad)
    # inverse: ky pass on the half plane, keep the stamp's rows, then the real kx pass
    cols = sfft.ifft(spec, axis=2, workers=1, overwrite_x=True)[:, :, :ny]
    real = sfft.irfft(cols, n=nout, axis=3, workers=1)[..., :nx]
    ok &= ~bad & np.isfinite(real).all(axis=(0, 2, 3))
    if not ok.all():
        real[:, ~ok] = 0.0
    return real, ok


def _unique_stamps(arr) -> tuple[np.ndarray, np.ndarray]:
    """First index of each distinct (bitwise) stamp, and each stamp's distinct index."""
    keys = {}
    first = []
    index = np.empty(len(arr), np.int64)
    for i in range(len(arr)):
        j = keys.setdefault(arr[i].tobytes(), len(keys))
        if j == len(first):
            first.append(i)
        index[i] = j
    return np.array(first, np.int64), index


def _is_conformal_rotation(rot: np.ndarray) -> np.ndarray:
    """Per object: True when ``Q`` is a signed permutation (a lattice rotation).

    Then the rotated PSF lies on the pixel lattice (U cancels exactly) and ``Q^T`` maps
    the square output band onto itself (the lattice identity of the noise path).
    """
    integer = np.isclose(rot, np.round(rot), rtol=0, atol=1e-12).all(axis=(1, 2))
    r = np.round(rot)
    orthogonal = np.isclose(np.einsum("nji,njk->nik", r, r), np.eye(2), rtol=0,
                            atol=1e-12).all(axis=(1, 2))
    return integer & orthogonal


def _kernel_spectrum(kernels: Kernels, pjac, jinv_t, kx, ky) -> np.ndarray:
    """Kernel transform on the output half plane (rows ky = -pi..pi), pixel frame."""
    if kernels.image is None:
        # |J^-T k|^2 = q00 kx^2 + 2 q01 kx ky + q11 ky^2: a separable product of 1-d
        # Gaussians, times the cross term only where the WCS is not conformal
        s2 = np.where(np.isfinite(kernels.sigma), kernels.sigma, 1.0) ** 2
        q00 = jinv_t[:, 0, 0] ** 2 + jinv_t[:, 1, 0] ** 2
        q01 = jinv_t[:, 0, 0] * jinv_t[:, 0, 1] + jinv_t[:, 1, 0] * jinv_t[:, 1, 1]
        q11 = jinv_t[:, 0, 1] ** 2 + jinv_t[:, 1, 1] ** 2
        gx = np.exp(-0.5 * (s2 * q00)[:, None] * kx**2)
        gy = np.exp(-0.5 * (s2 * q11)[:, None] * ky**2)
        out = np.zeros((len(s2), len(ky), len(kx)), np.complex128)
        out.real = gy[:, :, None] * gx[:, None, :]
        cross = np.flatnonzero(q01 != 0.0)
        if len(cross):
            out.real[cross] *= np.exp(-(s2 * q01)[cross, None, None] * np.outer(ky, kx))
        return out
    img = np.where(np.isfinite(kernels.image), kernels.image, 0.0)
    _, ky_n, kx_n = img.shape
    # exact DTFT about the stamp's true centre, times the interpolant's transform
    ex = np.exp(-1j * np.outer(kx, np.arange(kx_n) - (kx_n - 1) / 2))
    ey = np.exp(-1j * np.outer(ky, np.arange(ky_n) - (ky_n - 1) / 2))
    spec = ey[None] @ img @ ex.T[None]
    table = _uhat_table()
    ux = np.interp(np.abs(kx), np.arange(table.size) * 1e-4, table)
    uy = np.interp(np.abs(ky), np.arange(table.size) * 1e-4, table)
    return spec * np.outer(uy, ux)[None]
