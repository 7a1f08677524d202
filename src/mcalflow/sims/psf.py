"""PSF models of the paper's simulations and their pixelised images."""

from __future__ import annotations

import galsim
import numpy as np

#: Noll-index RMS (waves) of the Zernike aberrations of the RG sims (paper Table 2)
ZERNIKE_RMS: dict[int, float] = {
    4: 0.13,  # defocus
    5: 0.13,  # astigmatism
    6: 0.14,
    7: 0.06,  # coma
    8: 0.06,
    9: 0.05,  # trefoil
    10: 0.06,
    11: 0.03,  # spherical
}

BDK_PSF_FWHM = 0.9  # arcsec
BDK_PSF_BETA = 3.5
BDK_PSF_G2 = 0.025

# RG optics: a 4 m aperture at 800 nm with a 0.3 central obscuration. The Kolmogorov
# FWHM is set so the mean total FWHM is ~0.9 arcsec (measured: docs/sims.md).
RG_LAMBDA_NM = 800.0
RG_DIAMETER_M = 4.0
RG_OBSCURATION = 0.3
RG_ATMOS_FWHM = 0.91
# A smaller pupil grid than GalSim's default (1.5, 1.5): 10x faster, PSF images change
# by < 2e-4 of the peak since the atmosphere dominates; galaxy and PSF image use the
# same profile, so the simulation stays self-consistent.
RG_OVERSAMPLING = 1.0
RG_PAD_FACTOR = 1.0


def bdk_psf() -> galsim.GSObject:
    """Moffat beta=3.5, FWHM 0.9", sheared to g2 = 0.025 (paper section 5.1)."""
    return galsim.Moffat(beta=BDK_PSF_BETA, fwhm=BDK_PSF_FWHM).shear(g1=0.0, g2=BDK_PSF_G2)


def draw_zernikes(rng: np.random.Generator) -> np.ndarray:
    """Aberrations array (index = Noll index, waves) with Gaussian Table-2 draws."""
    aber = np.zeros(12)
    for noll, rms in ZERNIKE_RMS.items():
        aber[noll] = rng.normal(0.0, rms)
    return aber


def rg_psf(aberrations: np.ndarray) -> galsim.GSObject:
    """Kolmogorov atmosphere convolved with an aberrated optical PSF (section 5.2)."""
    optics = galsim.OpticalPSF(
        lam=RG_LAMBDA_NM,
        diam=RG_DIAMETER_M,
        obscuration=RG_OBSCURATION,
        aberrations=list(aberrations),
        scale_unit=galsim.arcsec,
        oversampling=RG_OVERSAMPLING,
        pad_factor=RG_PAD_FACTOR,
    )
    return galsim.Convolve(galsim.Kolmogorov(fwhm=RG_ATMOS_FWHM), optics)


def draw_psf_image(psf: galsim.GSObject, size: int, scale: float) -> np.ndarray:
    """The PSF with the pixel, centred on an odd ``size`` stamp, unit sum."""
    if size % 2 == 0:
        raise ValueError(f"PSF stamp size must be odd so the PSF is centred (got {size})")
    arr = psf.drawImage(nx=size, ny=size, scale=scale).array.astype(np.float64)
    return arr / arr.sum()
