"""Reconvolution kernels (DESIGN.md section 1.1), the same for every engine.

Each kernel is slightly larger than the PSF so that deconvolving by the PSF, shearing
and reconvolving does not amplify noise where the PSF has no power:

- ``fitgauss``: round Gaussian from the adaptive moments of the PSF image. With
  ``d = sqrt(lambda_max / (T/2))`` the kernel T is ``T (1 + 2(d - 1))^2``; then the
  metacal dilation ``1 + 2|step|`` covers the sheared PSF.
- ``symmetrize`` (paper section 6): the PSF averaged over rotations by multiples of 90
  and of 120 degrees (twelve 30-degree steps, which removes every azimuthal mode up to
  m = 12, including the spin-1/2/3 terms the 90/120/180 recipe targets), dilated by the
  same ``1 + 2(d - 1)`` that makes it cover the PSF's major axis, times ``1 + 2|step|``.
  It is drawn once on a grid that holds the rotated PSF stamp and used as an
  image by the engines.
- ``gauss``: the widest-needed round Gaussian that stays *below* the PSF's Fourier
  amplitude everywhere the PSF is above 1e-2 of its peak (so the ratio kernel/PSF never
  exceeds one in that band and the kernel is negligible beyond it), times
  ``1 + 2|step|``. Deterministic and conservative; the DFT of the PSF image is used.

Every kernel also carries its Gaussian-fit (adaptive) moments, used for ``T_ratio``
and by the ``gauss`` estimator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mcalflow import flags as F
from mcalflow.measure import admom
from mcalflow.metacal.wcs import center_offset, galsim_wcs
from mcalflow.registry import KERNELS

if TYPE_CHECKING:
    import galsim

SYMMETRIZE_ANGLES_DEG = tuple(range(0, 360, 30))
#: largest ``1 + 2(d - 1)``: d = sqrt(lambda_max / (T/2)) <= sqrt(2). The symmetrized
#: kernel grid is sized for it so an object's kernel never depends on its batch.
MAX_DILATION = 2.0 * np.sqrt(2.0) - 1.0
GAUSS_KERNEL_FLOOR = 1e-2
#: x interpolant for every InterpolatedImage of data (image, PSF, kernel, noise)
X_INTERPOLANT = "lanczos15"


@dataclass(frozen=True, eq=False)
class Kernels:
    """Reconvolution kernels of a batch.

    Attributes
    ----------
    kind : str
        ``fitgauss``, ``symmetrize`` or ``gauss``.
    sigma : ndarray (N,)
        Gaussian sigma in arcsec (``fitgauss``/``gauss``); NaN for ``symmetrize``.
    image : ndarray (N, ky, kx) or None
        For ``symmetrize``: the kernel drawn (unit sum, no extra pixel) on a square
        grid large enough for the rotated PSF stamp, centred on its true centre.
    Irr, Irc, Icc, T : ndarray (N,)
        Gaussian-fit moments of the kernel in arcsec^2.
    flags : ndarray (N,)
        PSF_FAILURE where the kernel could not be built.
    """

    kind: str
    sigma: np.ndarray
    image: np.ndarray | None
    Irr: np.ndarray
    Irc: np.ndarray
    Icc: np.ndarray
    T: np.ndarray
    flags: np.ndarray

    def subset(self, index) -> Kernels:
        """The kernels of the objects selected by ``index``."""
        return Kernels(
            kind=self.kind,
            sigma=self.sigma[index],
            image=None if self.image is None else self.image[index],
            Irr=self.Irr[index], Irc=self.Irc[index], Icc=self.Icc[index],
            T=self.T[index], flags=self.flags[index],
        )


def psf_moments(psf: np.ndarray, jacobian: np.ndarray, row0, col0) -> dict[str, np.ndarray]:
    """Adaptive moments of PSF images (uniform weight), in the sky frame."""
    return admom(psf, np.ones_like(psf), jacobian, np.asarray(row0), np.asarray(col0))


def make_kernels(
    kind: str,
    psf: np.ndarray,
    jacobian: np.ndarray,
    psf_row0: np.ndarray,
    psf_col0: np.ndarray,
    step: float,
    psf_mom: dict[str, np.ndarray] | None = None,
) -> Kernels:
    """Build the reconvolution kernel of every object.

    The kernel of ``kind`` is built by its entry of :data:`mcalflow.registry.KERNELS`
    (:func:`fitgauss_kernel`, :func:`symmetrize_kernel`, :func:`gauss_kernel`), which
    returns ``(sigma, image)``: a Gaussian sigma per object, or the kernel images.

    Parameters
    ----------
    kind : {"fitgauss", "symmetrize", "gauss"}
    psf : ndarray (N, py, px)
        Unit-sum PSF images (pixel included).
    jacobian : ndarray (N, 2, 2)
    psf_row0, psf_col0 : ndarray (N,)
        PSF centres.
    step : float
        Metacal shear step; every kernel is dilated by ``1 + 2|step|``.
    psf_mom : dict, optional
        Output of :func:`psf_moments`, when already measured.

    Returns
    -------
    Kernels
    """
    build = KERNELS.load(kind)
    n = psf.shape[0]
    if psf_mom is None:
        psf_mom = psf_moments(psf, jacobian, psf_row0, psf_col0)
    flags = np.where(psf_mom["flags"] != 0, F.PSF_FAILURE, 0).astype(np.int64)
    grow = 1.0 + 2.0 * abs(step)
    T = psf_mom["T"]
    lam_max = _largest_eigenvalue(psf_mom["Irr"], psf_mom["Irc"], psf_mom["Icc"])
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sqrt(lam_max / (T / 2.0))
    dilation = 1.0 + 2.0 * (d - 1.0)
    sigma, image = build(psf, jacobian, psf_row0, psf_col0, T, dilation, grow, flags)

    if image is None:
        bad = ~np.isfinite(sigma) | (sigma <= 0)
        flags[bad] |= F.PSF_FAILURE
        s2 = np.where(bad, np.nan, sigma**2)
        Irr, Irc, Icc = s2, np.zeros(n), s2
    else:
        ky, kx = image.shape[1:]
        mom = admom(image, np.ones_like(image), jacobian,
                    np.full(n, (ky - 1) / 2.0), np.full(n, (kx - 1) / 2.0))
        flags[mom["flags"] != 0] |= F.PSF_FAILURE
        Irr, Irc, Icc = mom["Irr"], mom["Irc"], mom["Icc"]
    return Kernels(kind=kind, sigma=sigma, image=image, Irr=Irr, Irc=Irc, Icc=Icc,
                   T=Irr + Icc, flags=flags)


# The kernel builders of :data:`mcalflow.registry.KERNELS`: one contract,
# ``build(psf, jacobian, psf_row0, psf_col0, T, dilation, grow, flags) -> (sigma, image)``
# with the PSF stamps and centres of :func:`make_kernels`, the PSFs' adaptive-moment
# ``T`` and ``dilation = 1 + 2(d - 1)`` (N,), the metacal growth ``grow = 1 + 2|step|`` and
# the PSF flags so far (N,); ``sigma`` (N,) in arcsec (NaN for image kernels) and
# ``image`` (N, ky, kx) or None for Gaussian kernels.
def fitgauss_kernel(psf: np.ndarray, jacobian: np.ndarray, psf_row0: np.ndarray,
                    psf_col0: np.ndarray, T: np.ndarray, dilation: np.ndarray, grow: float,
                    flags: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """``fitgauss``: round Gaussian of ``T dilation^2``, grown by ``grow``."""
    return np.sqrt(T * dilation**2 / 2.0) * grow, None


def gauss_kernel(psf: np.ndarray, jacobian: np.ndarray, psf_row0: np.ndarray,
                 psf_col0: np.ndarray, T: np.ndarray, dilation: np.ndarray, grow: float,
                 flags: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """``gauss``: the round Gaussian below the PSF's transform, grown by ``grow``."""
    n = psf.shape[0]
    return np.array([_gauss_sigma(psf[i], jacobian[i]) for i in range(n)]) * grow, None


def symmetrize_kernel(psf: np.ndarray, jacobian: np.ndarray, psf_row0: np.ndarray,
                      psf_col0: np.ndarray, T: np.ndarray, dilation: np.ndarray, grow: float,
                      flags: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """``symmetrize``: the rotation-averaged PSF dilated by ``dilation grow``, drawn on a
    grid that holds the most dilated one (zero where ``flags`` are set)."""
    n = psf.shape[0]
    size = _symmetrized_size(psf.shape[1:], MAX_DILATION * grow)
    image = np.zeros((n, size, size))
    for i in range(n):
        if flags[i] == 0:
            image[i] = _draw_symmetrized(psf[i], jacobian[i], psf_row0[i], psf_col0[i],
                                         dilation[i] * grow, size)
    return np.full(n, np.nan), image


def galsim_kernel(kernels: Kernels, i: int, jacobian: np.ndarray) -> galsim.GSObject:
    """The GalSim profile of kernel ``i`` (sky frame)."""
    import galsim  # only the GalSim engine and symmetrize need it (see wcs.py)

    if kernels.image is None:
        return galsim.Gaussian(sigma=float(kernels.sigma[i]))
    img = galsim.Image(kernels.image[i], wcs=galsim_wcs(jacobian))
    return galsim.InterpolatedImage(img, x_interpolant=X_INTERPOLANT)


def _largest_eigenvalue(Irr, Irc, Icc):
    half_tr = 0.5 * (Irr + Icc)
    return half_tr + np.sqrt(0.25 * (Icc - Irr) ** 2 + Irc**2)


def _symmetrized_size(psf_shape, dilation: float) -> int:
    """Odd square size that holds the rotated copies of the whole PSF stamp, dilated.

    A kernel cut at the PSF's (square, in pixels) stamp edge would not be round in the
    sky frame for a rotated or sheared WCS.
    """
    half = 0.5 * np.hypot(*psf_shape) * dilation
    return 2 * int(np.ceil(half)) + 1


def _draw_symmetrized(psf, jacobian, row0, col0, dilation, size) -> np.ndarray:
    import galsim  # only the symmetrize kernel needs it here (see wcs.py)

    wcs = galsim_wcs(jacobian)
    psf_ii = galsim.InterpolatedImage(
        galsim.Image(psf, wcs=wcs), x_interpolant=X_INTERPOLANT,
        offset=center_offset(psf.shape, row0, col0),
    )
    rotated = [psf_ii.rotate(a * galsim.degrees) for a in SYMMETRIZE_ANGLES_DEG]
    sym = galsim.Sum(rotated) / len(rotated)
    out = galsim.Image(size, size, wcs=wcs, dtype=np.float64)
    sym.dilate(dilation).withFlux(1.0).drawImage(image=out, method="no_pixel")
    arr = out.array.copy()
    return arr / arr.sum()


def _gauss_sigma(psf: np.ndarray, jacobian: np.ndarray, pad: int = 4) -> float:
    """Smallest round-Gaussian sigma with exp(-k^2 s^2 / 2) <= |P(k)| / P(0) where P >= 1e-2."""
    if not np.all(np.isfinite(psf)) or psf.sum() <= 0:
        return np.nan
    ny, nx = psf.shape
    amp = np.abs(np.fft.fft2(psf, s=(pad * ny, pad * nx)))
    amp /= amp[0, 0]
    kr = 2 * np.pi * np.fft.fftfreq(pad * ny)[:, None]
    kc = 2 * np.pi * np.fft.fftfreq(pad * nx)[None, :]
    # k_pix = J^T k_sky, so k_sky = J^-T k_pix
    jinv_t = np.linalg.inv(np.asarray(jacobian)).T
    ku = jinv_t[0, 0] * kr + jinv_t[0, 1] * kc
    kv = jinv_t[1, 0] * kr + jinv_t[1, 1] * kc
    k2 = ku**2 + kv**2
    band = (amp >= GAUSS_KERNEL_FLOOR) & (k2 > 0)
    if not band.any():
        return np.nan
    s2 = np.max(-2.0 * np.log(amp[band]) / k2[band])
    return float(np.sqrt(s2)) if s2 > 0 else np.nan
