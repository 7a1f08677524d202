"""Galaxy models: bulge + disk + knots (BDK), stars and real galaxies (RG).

Each ``draw_*`` function takes a NumPy generator and returns plain parameters (the
truth-table row); each ``build_*`` function turns parameters into an unsheared GalSim
object. Keeping the two apart lets members of a design rebuild the same galaxy.
"""

from __future__ import annotations

from dataclasses import dataclass

import galsim
import numpy as np

from mcalflow.sims.cosmos import SizeFluxKDE
from mcalflow.sims.ellipticity import sample_e

SIGMA_DISK = 0.2
SIGMA_BULGE = 0.1
N_KNOTS = 100


@dataclass(frozen=True)
class BDKParams:
    """Parameters of one BDK galaxy (or star when ``is_star``)."""

    hlr: float
    flux: float
    e1_disk: float
    e2_disk: float
    e1_bulge: float
    e2_bulge: float
    fbulge: float
    fknots: float
    knot_seed: int
    is_star: bool = False


def draw_bdk(rng: np.random.Generator, kde: SizeFluxKDE, star_fraction: float = 0.0,
             knots: bool = True) -> BDKParams:
    """Draw one BDK galaxy; a fixed number of deviates whatever the branch.

    Always drawing every deviate keeps a galaxy's parameters identical whether or
    not stars or knots are switched on.
    """
    hlr, flux = kde.sample(rng)
    e1d, e2d = sample_e(rng, SIGMA_DISK)
    e1b, e2b = sample_e(rng, SIGMA_BULGE)
    fbulge, fknots, ustar = rng.random(3)
    knot_seed = int(rng.integers(1, 2**31 - 1))
    is_star = bool(ustar < star_fraction)
    return BDKParams(
        hlr=hlr, flux=flux, e1_disk=float(e1d), e2_disk=float(e2d),
        e1_bulge=float(e1b), e2_bulge=float(e2b), fbulge=float(fbulge),
        fknots=float(fknots) if knots else 0.0, knot_seed=knot_seed, is_star=is_star,
    )


def build_bdk_components(p: BDKParams) -> list[galsim.GSObject]:
    """Unsheared BDK galaxy as [smooth part, knots] (or a point source for a star).

    The parts are returned separately so each is convolved with the PSF on its own
    FFT grid: the knots (delta functions) need none of the de Vaucouleurs k-range,
    which makes rendering several times faster than convolving the sum.
    """
    if p.is_star:
        return [galsim.DeltaFunction(flux=p.flux)]
    bulge = galsim.DeVaucouleurs(half_light_radius=p.hlr, flux=p.flux * p.fbulge)
    bulge = bulge.shear(g1=p.e1_bulge, g2=p.e2_bulge)
    disk_flux = p.flux * (1.0 - p.fbulge)
    disk = galsim.Exponential(half_light_radius=p.hlr, flux=disk_flux * (1 - p.fknots))
    parts = [galsim.Add([bulge, disk.shear(g1=p.e1_disk, g2=p.e2_disk)])]
    if p.fknots > 0:
        knots = galsim.RandomKnots(
            N_KNOTS, half_light_radius=p.hlr, flux=disk_flux * p.fknots,
            rng=galsim.BaseDeviate(p.knot_seed),
        )
        parts.append(knots.shear(g1=p.e1_disk, g2=p.e2_disk))
    return parts


def build_bdk(p: BDKParams) -> galsim.GSObject:
    """Unsheared BDK galaxy (or star) as one GalSim object."""
    return galsim.Add(build_bdk_components(p))


@dataclass(frozen=True)
class RGParams:
    """Parameters of one real galaxy: catalog, index, flux and orientation."""

    catalog: int
    index: int
    flux: float
    theta: float  # radians


class RealGalaxySource:
    """The union of one or more ``galsim.RealGalaxyCatalog`` files.

    Parameters
    ----------
    catalogs : list of (file name, directory)
        RealGalaxyCatalog inputs (any COSMOS sample works, e.g. GalSim's download).
    """

    def __init__(self, catalogs: list[tuple[str, str]]):
        self.specs = [(str(f), str(d)) for f, d in catalogs]
        self._cats = [galsim.RealGalaxyCatalog(f, dir=d) for f, d in self.specs]
        self.sizes = np.array([c.nobjects for c in self._cats])

    def __getstate__(self):  # catalogs hold open FITS data; rebuild in each worker
        return {"specs": self.specs}

    def __setstate__(self, state):
        self.__init__(state["specs"])

    @property
    def n(self) -> int:
        return int(self.sizes.sum())

    def draw(self, rng: np.random.Generator, kde: SizeFluxKDE) -> RGParams:
        """A uniformly chosen galaxy of the union, KDE flux, random orientation."""
        k = int(rng.integers(self.n))
        cat = int(np.searchsorted(np.cumsum(self.sizes), k, side="right"))
        index = k - int(self.sizes[:cat].sum())
        _, flux = kde.sample(rng)
        return RGParams(catalog=cat, index=index, flux=flux, theta=float(rng.uniform(0, 2 * np.pi)))

    def build(self, p: RGParams) -> galsim.GSObject:
        """The real galaxy (HST PSF deconvolved), rotated, at the requested flux."""
        gal = galsim.RealGalaxy(self._cats[p.catalog], index=p.index, flux=p.flux)
        return gal.rotate(p.theta * galsim.radians)
