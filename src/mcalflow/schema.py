"""The catalog schema: every column, its type, units and meaning, in one place.

One row per input object. Object columns first, then ``{q}_{t}`` for every quantity
``q`` in :data:`TYPE_QUANTITIES` and metacal type ``t`` in
:data:`mcalflow.config.TYPES`. Shapes are in the sky frame (u = east-ish, v = north-ish
of the WCS Jacobian); sizes are in arcsec^2.
"""

from __future__ import annotations

import pyarrow as pa

from mcalflow.config import TYPES

OBJECT_COLUMNS: dict[str, tuple[pa.DataType, str]] = {
    "id": (pa.int64(), "object id (seeds fixnoise)"),
    "ra": (pa.float64(), "right ascension [deg] (NaN if unknown)"),
    "dec": (pa.float64(), "declination [deg] (NaN if unknown)"),
    "patch": (pa.int64(), "jackknife patch / group index (-1 if unset)"),
    "flags": (pa.int64(), "object-level flag bits (input, PSF, metacal); see mcalflow.flags"),
    "mfrac": (pa.float64(), "fraction of stamp pixels replaced by the Gaussian model"),
    "psf_T": (pa.float64(), "adaptive-moments T = Irr + Icc of the PSF image [arcsec^2]"),
    "psf_e1": (pa.float64(), "PSF distortion e1 = (Icc - Irr) / T"),
    "psf_e2": (pa.float64(), "PSF distortion e2 = 2 Irc / T"),
}

TYPE_QUANTITIES: dict[str, tuple[pa.DataType, str]] = {
    "flags": (pa.int64(), "estimator flag bits OR object flags for this type"),
    "e1": (pa.float64(), "shape component 1 (am/wmom: distortion; gauss: reduced shear g)"),
    "e2": (pa.float64(), "shape component 2"),
    "T": (pa.float64(), "size T = Irr + Icc [arcsec^2] (gauss: pre-kernel Gaussian)"),
    "T_ratio": (pa.float64(), "T / T_kernel, T_kernel from the Gaussian fit to the kernel"),
    "s2n": (pa.float64(), "model S/N: sqrt(sum w m^2) of the best-fit Gaussian model m"),
    "flux": (pa.float64(), "flux of the best-fit Gaussian model [image units]"),
}


def column_name(quantity: str, mtype: str) -> str:
    """Catalog column of ``quantity`` measured on metacal type ``mtype``: ``"e1_1p"``."""
    return f"{quantity}_{mtype}"


def catalog_schema() -> pa.Schema:
    """The pyarrow schema of a measurement table, with descriptions as field metadata."""
    fields = [
        pa.field(name, dtype, metadata={"description": doc})
        for name, (dtype, doc) in OBJECT_COLUMNS.items()
    ]
    for t in TYPES:
        for q, (dtype, doc) in TYPE_QUANTITIES.items():
            meta = {"description": f"{doc} ({t})"}
            fields.append(pa.field(column_name(q, t), dtype, metadata=meta))
    return pa.schema(fields)
