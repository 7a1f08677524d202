"""MetacalConfig: every knob of one measurement, in one immutable value."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from mcalflow.errors import McalflowValueError
from mcalflow.registry import ENGINES, ESTIMATORS, KERNELS

__all__ = ["MetacalConfig", "TYPES", "TYPE_SHEARS", "KERNELS", "ESTIMATORS", "ENGINES"]

TYPES = ("noshear", "1p", "1m", "2p", "2m")

#: the shear (g1, g2) applied for each metacal type, in units of ``step``
TYPE_SHEARS = {
    "noshear": (0.0, 0.0),
    "1p": (1.0, 0.0),
    "1m": (-1.0, 0.0),
    "2p": (0.0, 1.0),
    "2m": (0.0, -1.0),
}


@dataclass(frozen=True)
class MetacalConfig:
    """Configuration of a metacal measurement.

    Parameters
    ----------
    kernel : {"fitgauss", "symmetrize", "gauss"}
        Reconvolution kernel (DESIGN.md section 1.1), a name of
        :data:`~mcalflow.registry.KERNELS`.
    estimator : {"am", "wmom", "gauss"}
        Shape estimator run on every metacal image, a name of
        :data:`~mcalflow.registry.ESTIMATORS`.
    step : float
        Shear step; the types are sheared by +/- step, so Delta gamma = 2 step.
    fixnoise : bool
        Add the rotated, metacal-processed noise field (paper section 4.1).
    seed : int
        Run seed; fixnoise noise is drawn from (seed, object id).
    engine : {"galsim", "fourier"}
        Image-operation engine, a name of :data:`~mcalflow.registry.ENGINES`.
    types : tuple of str
        Metacal types to produce; the catalog always has all five columns groups,
        types not requested are filled with NO_ATTEMPT.
    symmetrize_mask : bool
        Symmetrize bad-pixel masks by a 90-degree rotation before replacement.
    max_mfrac : float
        Objects with a larger masked fraction are flagged TOO_MANY_MASKED.
    wmom_fwhm : float
        FWHM in arcsec of the fixed Gaussian weight of ``wmom``.
    """

    kernel: str = "fitgauss"
    estimator: str = "am"
    step: float = 0.01
    fixnoise: bool = True
    seed: int = 0
    engine: str = "fourier"
    types: tuple[str, ...] = TYPES
    symmetrize_mask: bool = False
    max_mfrac: float = 0.5
    wmom_fwhm: float = 1.2

    def __post_init__(self):
        KERNELS.check(self.kernel)
        ESTIMATORS.check(self.estimator)
        ENGINES.check(self.engine)
        object.__setattr__(self, "types", tuple(self.types))
        for t in self.types:
            _check("type", t, TYPES)
        if not 0 < self.step < 0.5:
            raise McalflowValueError("step must be in (0, 0.5)", self.step)
        if not 0 <= self.max_mfrac <= 1:
            raise McalflowValueError("max_mfrac must be in [0, 1]", self.max_mfrac)

    def to_dict(self) -> dict:
        """Plain-JSON form (tuples become lists)."""
        d = asdict(self)
        d["types"] = list(self.types)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> MetacalConfig:
        """Build from a mapping, rejecting unknown keys with a clear error."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise McalflowValueError("unknown metacal config keys", sorted(unknown),
                                     sorted(names))
        return cls(**d)


def _check(what: str, value, allowed) -> None:
    if value not in allowed:
        raise McalflowValueError(f"unknown {what}", value, list(allowed))
