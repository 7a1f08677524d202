"""Joint size-flux distribution of galaxies: a log-space Gaussian KDE of COSMOS fits.

The shared catalog (100 COSMOS galaxies with F814W < 23.5, GalSim's parametric
format) is brighter than the paper's 25.2-limited sample, so the sampled fluxes are
multiplied by ``flux_scale``; only flux over noise matters, and the scale and noise
level are chosen together (docs/sims.md) to reach the paper's S/N distribution.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import fitsio
import numpy as np

from mcalflow.sims.paths import shared_file

FITS_NAME = "real_galaxy_catalog_23.5_example_fits.fits"


@dataclass(frozen=True, eq=False)
class SizeFluxKDE:
    """Gaussian KDE in (ln hlr, ln flux) with Scott's bandwidth.

    Attributes
    ----------
    points : ndarray (n, 2)
        ``ln hlr [arcsec], ln flux`` of the catalog galaxies.
    chol : ndarray (2, 2)
        Cholesky factor of the kernel covariance.
    flux_scale : float
        Multiplier applied to sampled fluxes.
    hlr_range : tuple of float
        Sampled sizes are clipped to this range [arcsec] (a KDE tail can reach
        sizes no 48-pixel stamp holds).
    """

    points: np.ndarray
    chol: np.ndarray
    flux_scale: float = 1.0
    hlr_range: tuple[float, float] = (0.1, 2.0)

    @classmethod
    def from_points(cls, hlr, flux, flux_scale: float = 1.0, **kw) -> SizeFluxKDE:
        pts = np.column_stack([np.log(hlr), np.log(flux)])
        cov = np.cov(pts, rowvar=False) * len(pts) ** (-2.0 / 6.0)  # Scott, d = 2
        return cls(points=pts, chol=np.linalg.cholesky(cov), flux_scale=flux_scale, **kw)

    @classmethod
    def cosmos(cls, path: str | Path | None = None, flux_scale: float = 1.0) -> SizeFluxKDE:
        """The KDE of the Sersic fits (``hlr[:, 0]``, ``flux[:, 0]``) of viable galaxies."""
        path = Path(path) if path is not None else shared_file("cosmos_fits", FITS_NAME)
        data = fitsio.read(str(path), columns=["hlr", "flux", "viable_sersic"])
        ok = (data["viable_sersic"] == 1) & (data["hlr"][:, 0] > 0) & (data["flux"][:, 0] > 0)
        return cls.from_points(data["hlr"][ok, 0], data["flux"][ok, 0], flux_scale=flux_scale)

    def sample(self, rng: np.random.Generator, size: int | None = None):
        """Draw ``(hlr, flux)``: a random catalog point plus a kernel deviate."""
        n = 1 if size is None else size
        j = rng.integers(len(self.points), size=n)
        x = self.points[j] + rng.standard_normal((n, 2)) @ self.chol.T
        hlr = np.clip(np.exp(x[:, 0]), *self.hlr_range)
        flux = np.exp(x[:, 1]) * self.flux_scale
        if size is None:
            return float(hlr[0]), float(flux[0])
        return hlr, flux
