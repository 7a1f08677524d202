"""The paper's toy model (section 9): analytic shapes, shear and metacalibration.

Each object has an intrinsic reduced-shear ellipticity ``e`` from P(e); the field
shear is added with the exact Seitz & Schneider (1997) formula for this kind of
ellipticity, ``(e + g) / (1 + conj(g) e)`` (no distortion formula is involved:
``e`` is g-type throughout). The "measured" shape is ``0.6 e' + n`` -- a response
below one, as for a PSF-convolved estimator -- with Gaussian noise ``n`` of 0.2 per
component. Metacal is analytic: the noiseless sheared shape ``e'`` is sheared again
by +/- ``step`` along each axis with the same formula, multiplied by 0.6, and the
same noise ``n`` is added (the image-level analogue is fixnoise removing the sheared
noise). Shapes with ``|e| >= 1`` are truncated: flagged in that type's ``flags``, so
the cut is a selection whose response ``R_S`` the estimator must include.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from mcalflow.config import TYPE_SHEARS, TYPES
from mcalflow.schema import catalog_schema
from mcalflow.sims.ellipticity import add_shear_g, sample_e

#: flag bit set in ``flags_{t}`` when ``|e_t| >= 1`` (the toy's truncation)
TRUNCATED = 1
#: objects per random block; a slice is regenerated from the blocks it touches
BLOCK = 1 << 16


@dataclass(frozen=True)
class ToyConfig:
    """Parameters of the toy model.

    Parameters
    ----------
    sigma_e : float
        Width of P(e).
    response : float
        Multiplier of the sheared shape (0.6 in the paper).
    noise : float
        Gaussian shape noise per component.
    step : float
        Metacal shear step.
    """

    sigma_e: float = 0.2
    response: float = 0.6
    noise: float = 0.2
    step: float = 0.01


def toy_draws(seed: int, start: int, stop: int, cfg: ToyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsic complex ``e`` and noise ``n`` of objects ``start..stop``.

    Drawn block by block from ``default_rng([seed, 5, block])`` so a slice does not
    depend on how a run was split.
    """
    e, n = [], []
    for b in range(start // BLOCK, (stop - 1) // BLOCK + 1):
        rng = np.random.default_rng([seed, 5, b])
        e1, e2 = sample_e(rng, cfg.sigma_e, BLOCK)
        nz = rng.normal(0.0, cfg.noise, (2, BLOCK))
        lo, hi = max(start - b * BLOCK, 0), min(stop - b * BLOCK, BLOCK)
        e.append((e1 + 1j * e2)[lo:hi])
        n.append((nz[0] + 1j * nz[1])[lo:hi])
    return np.concatenate(e), np.concatenate(n)


def toy_shapes(e: np.ndarray, noise: np.ndarray, g: complex, cfg: ToyConfig) -> dict:
    """Measured complex shape for every metacal type: ``{type: e_t}``."""
    sheared = add_shear_g(e, g)
    out = {}
    for t in TYPES:
        s1, s2 = TYPE_SHEARS[t]
        mcal = add_shear_g(sheared, cfg.step * (s1 + 1j * s2))
        out[t] = cfg.response * mcal + noise
    return out


def toy_catalog(
    seed: int,
    n: int,
    g: tuple[float, float],
    cfg: ToyConfig = ToyConfig(),
    rotate: bool = False,
    start: int = 0,
) -> pa.Table:
    """A catalog table (``mcalflow.schema`` columns) of the toy model.

    Parameters
    ----------
    seed, n, start : int
        Run seed and object index range ``start..start+n``; ids are the indices, so
        members of a design (+g/-g, rotated) share ids.
    g : (float, float)
        Field shear.
    rotate : bool
        Rotate the intrinsic shape by 90 degrees (``e -> -e``), keeping the noise.

    Notes
    -----
    Quantities the toy has no notion of are filled so cuts behave: ``T = T_ratio =
    flux = 1``, ``s2n = inf``, PSF moments 0, ``ra = dec = NaN``, ``patch = id``.
    """
    e, noise = toy_draws(seed, start, start + n, cfg)
    if rotate:
        e = -e
    shapes = toy_shapes(e, noise, complex(g[0], g[1]), cfg)
    ids = np.arange(start, start + n, dtype=np.int64)
    cols: dict[str, np.ndarray] = {
        "id": ids,
        "ra": np.full(n, np.nan),
        "dec": np.full(n, np.nan),
        "patch": ids,
        "flags": np.zeros(n, np.int64),
        "mfrac": np.zeros(n),
        "psf_T": np.zeros(n),
        "psf_e1": np.zeros(n),
        "psf_e2": np.zeros(n),
    }
    for t in TYPES:
        et = shapes[t]
        cols[f"flags_{t}"] = np.where(np.abs(et) >= 1, TRUNCATED, 0).astype(np.int64)
        cols[f"e1_{t}"] = et.real
        cols[f"e2_{t}"] = et.imag
        cols[f"T_{t}"] = np.ones(n)
        cols[f"T_ratio_{t}"] = np.ones(n)
        cols[f"s2n_{t}"] = np.full(n, np.inf)
        cols[f"flux_{t}"] = np.ones(n)
    schema = catalog_schema()
    return pa.Table.from_arrays([pa.array(cols[f.name], f.type) for f in schema], schema=schema)
