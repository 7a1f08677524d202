"""SimConfig: every knob of one image simulation, in one immutable value."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from mcalflow.sims.design import Member, design_members

KINDS = ("bdk", "rg")
#: how BDK stamps are drawn: the k-space renderer (mcalflow.sims.kdraw) or GalSim's
#: drawImage; RG galaxies are always drawn by GalSim
RENDERERS = ("kspace", "galsim")

#: default noise level and flux rescaling of the BDK/RG sims (see docs/sims.md)
DEFAULT_NOISE_SIGMA = 1.0
DEFAULT_FLUX_SCALE = 1.75


@dataclass(frozen=True)
class SimConfig:
    """Configuration of a BDK or RG image simulation.

    Parameters
    ----------
    kind : {"bdk", "rg"}
    n : int
        Number of galaxies (each drawn once per member).
    seed : int
        Run seed; object ``i`` draws from ``default_rng([seed, stream, i])``.
    shear : (float, float) or None
        Field shear; ``None`` for RG means fields of random constant shear.
    noise_sigma : float
        Gaussian pixel noise, the same for every object.
    flux_scale : float
        Multiplier of the COSMOS KDE fluxes.
    box_size, psf_size : int
        Stamp sizes (the PSF stamp is odd so the PSF is centred).
    scale : float
        Pixel scale [arcsec].
    knots : bool
        BDK disks carry knots.
    stars : float
        Fraction of objects that are stars.
    bad_pixels : float
        Fraction of stamps with a bad pixel or column.
    mask_rotate : bool
        Complete each mask with its 90-degree rotation.
    preselect : float or None
        Keep objects with admom S/N above this on the reference member.
    paired, negate_noise, rotate : bool
        The design (see :mod:`mcalflow.sims.design`).
    field_size : int
        Objects per constant-shear field when ``shear`` is None.
    field_gmin, field_gmax : float
        Range of ``|g|`` of those fields.
    catalogs : tuple of (str, str)
        RealGalaxyCatalog (file, dir) pairs for RG; empty means the shared ones.
    patch_size : int
        Galaxies per jackknife patch (``patch = id // patch_size``).
    renderer : {"kspace", "galsim"} or None
        How BDK stamps are drawn (default ``"kspace"``: :mod:`mcalflow.sims.kdraw`,
        tested equal to GalSim's drawImage); RG needs ``"galsim"`` (its default).
    """

    kind: str = "bdk"
    n: int = 1000
    seed: int = 0
    shear: tuple[float, float] | None = (0.02, 0.0)
    noise_sigma: float = DEFAULT_NOISE_SIGMA
    flux_scale: float = DEFAULT_FLUX_SCALE
    box_size: int = 48
    psf_size: int = 25
    scale: float = 0.263
    knots: bool = True
    stars: float = 0.0
    bad_pixels: float = 0.0
    mask_rotate: bool = False
    preselect: float | None = None
    paired: bool = False
    negate_noise: bool = False
    rotate: bool = False
    field_size: int = 1000
    field_gmin: float = 0.01
    field_gmax: float = 0.08
    catalogs: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    patch_size: int = 1
    renderer: str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS} (got {self.kind!r})")
        if self.shear is None and self.kind != "rg":
            raise ValueError("shear=None (random fields) is only for kind='rg'")
        if self.shear is not None:
            object.__setattr__(self, "shear", (float(self.shear[0]), float(self.shear[1])))
        object.__setattr__(self, "catalogs", tuple((str(f), str(d)) for f, d in self.catalogs))
        for name in ("stars", "bad_pixels"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1] (got {getattr(self, name)!r})")
        if self.n < 0 or self.noise_sigma < 0 or self.patch_size < 1:
            raise ValueError("n and noise_sigma must be >= 0, patch_size >= 1")
        if self.renderer is None:
            object.__setattr__(self, "renderer", "kspace" if self.kind == "bdk" else "galsim")
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS} (got {self.renderer!r})")
        if self.kind == "rg" and self.renderer != "galsim":
            raise ValueError("RG galaxies are drawn by GalSim only (renderer='galsim')")
        design_members(self.paired, self.negate_noise, self.rotate)  # validates

    @property
    def members(self) -> list[Member]:
        return design_members(self.paired, self.negate_noise, self.rotate)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["shear"] = None if self.shear is None else list(self.shear)
        d["catalogs"] = [list(c) for c in self.catalogs]
        return d
