"""The measurement: a StampBatch in, one catalog row per object out.

:func:`measure_batch` composes the metacal images (:mod:`mcalflow.metacal`) with an
estimator (:mod:`mcalflow.measure`) into the catalog table (:mod:`mcalflow.schema`). It
sits above both packages (metacal already imports measure, for the kernels' moments), so
the import graph stays acyclic.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from mcalflow import flags as F
from mcalflow.config import TYPES, MetacalConfig
from mcalflow.measure.dispatch import run_estimator
from mcalflow.measure.result import as_dict, new_result
from mcalflow.metacal import MetacalImages, get_metacal
from mcalflow.numerics import NUMERICS_VERSION  # noqa: F401 - its documented home
from mcalflow.schema import catalog_schema, column_name
from mcalflow.stamps import StampBatch


def measure_batch(batch: StampBatch, config: MetacalConfig | None = None) -> pa.Table:
    """Metacal-measure every object of a batch.

    Parameters
    ----------
    batch : StampBatch
    config : MetacalConfig, optional

    Returns
    -------
    pyarrow.Table
        Exactly ``len(batch)`` rows in input order, with the columns of
        :func:`mcalflow.schema.catalog_schema`. Objects that could not be measured are
        flagged (object ``flags`` and every ``flags_{t}``), with NaN measurements.
    """
    config = config or MetacalConfig()
    mcal = get_metacal(batch, config)
    return build_table(batch, mcal, config)


def measure_types(batch: StampBatch, mcal: MetacalImages, config: MetacalConfig) -> dict:
    """Estimator results for every type of ``config.types``: ``{type: result dict}``.

    Every type is measured from the estimator's own start, the same function of its
    image alone. Metacalibration's selection response needs exactly that: a sheared
    image must be measured as a real image with that shear would be. Starting the
    sheared types from noshear's result (its weight mapped by the applied shear, as
    NUMERICS_VERSION 2-9 did) reaches the same fixed point where ``am`` converges
    cleanly, but at low S/N it changes which sheared types fail or where they converge
    (S/N 7-10: 19 sheared-type flags of 744 objects differ), and with it the selection.
    In the 4e6-object validation m at S/N > 7 moved from +1.3e-3 +/- 1.9e-3 (cold
    starts) to +6.1e-3 +/- 1.8e-3 (warm starts), so the warm start is not used
    (docs/validation.md, session 14).
    """
    k = mcal.kernels
    todo = np.flatnonzero(mcal.flags == 0)
    jac, row0, col0 = batch.jacobian[todo], batch.row0[todo], batch.col0[todo]
    kmom = (k.Irr[todo], k.Irc[todo], k.Icc[todo])
    out = {}
    for t in config.types:
        res = _empty(len(batch))
        if len(todo):
            sub = run_estimator(config.estimator, mcal.image(t)[todo], mcal.weight[todo],
                                jac, row0, col0, kmom, wmom_fwhm=config.wmom_fwhm)
            for key in res:
                res[key][todo] = sub[key]
        res["T_ratio"] = res["T"] / k.T
        out[t] = res
    return out


def build_table(batch: StampBatch, mcal: MetacalImages, config: MetacalConfig) -> pa.Table:
    """Assemble the catalog table from metacal images (runs the estimator)."""
    n = len(batch)
    results = measure_types(batch, mcal, config)
    nan = np.full(n, np.nan)
    obj_flags = mcal.flags
    cols: dict[str, np.ndarray] = {
        "id": batch.ids,
        "ra": nan if batch.ra is None else batch.ra,
        "dec": nan if batch.dec is None else batch.dec,
        "patch": np.full(n, -1, dtype=np.int64) if batch.patch is None else batch.patch,
        "flags": obj_flags,
        "mfrac": mcal.mfrac,
        "psf_T": mcal.psf_mom["T"],
        "psf_e1": mcal.psf_mom["e1"],
        "psf_e2": mcal.psf_mom["e2"],
    }
    for t in TYPES:
        res = results.get(t)
        if res is None:  # type not requested
            res = _empty(n)
            res["flags"][:] = F.NO_ATTEMPT
            res["T_ratio"] = nan
        flags_t = res["flags"] | obj_flags
        flags_t[obj_flags != 0] |= F.NO_ATTEMPT
        cols[column_name("flags", t)] = flags_t
        for q in ("e1", "e2", "T", "T_ratio", "s2n", "flux"):
            cols[column_name(q, t)] = np.where(flags_t == 0, res[q], np.nan)
    schema = catalog_schema()
    return pa.Table.from_arrays([pa.array(cols[f.name], type=f.type) for f in schema],
                                schema=schema)


def _empty(n: int) -> dict[str, np.ndarray]:
    """An estimator result of ``n`` objects not measured (yet): flags 0, NaN values."""
    return as_dict(new_result(n))
