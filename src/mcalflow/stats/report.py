"""RunReport: what a run's summary, figure and dashboard show, as mergeable sums.

Flag counts per bit and type, histograms on fixed bins (noshear S/N, T_ratio, per-object
R11/R22, mfrac) and objects per patch. Like :class:`~mcalflow.stats.sums.ShearSums`
every variable is a plain count or sum, so reports of parts merge with ``+`` and the
driver never needs a catalog row (DESIGN.md section 6).

Dataset layout::

    nobj          []                  objects
    flag_bits     [ftype, bit]        objects with the bit set
    n_flagged     [ftype]             objects with any bit set
    hist_<q>      [<q>_bin]           counts; the first and last bins hold what falls
                                      below / above the edges (NaN is not counted)
    sum_<q>       [], n_<q> []        sum and count of the finite values (for means)
    patch_count   [patch]             objects per jackknife patch
    parts, resumed_parts, missing_parts []   parts summed, of which read back from a
                                      previous run; parts not there (summarize)

``ftype`` is ``object`` (the object flags), ``any`` (the OR of every type's flags) and
each metacal type.
"""

from __future__ import annotations

import numpy as np

from mcalflow._xr import xr
from mcalflow.config import TYPES
from mcalflow.flags import FLAG_NAMES
from mcalflow.stats.coords import add_aligned, cached_coords
from mcalflow.stats.table import as_columns

#: flag "types": object flags, the OR over types, then each metacal type
FTYPES = ("object", "any", *TYPES)
NBITS = 63
#: fixed histogram edges (inner edges; an under- and an overflow bin are added) so that
#: reports of any parts add up. Log S/N from 0.1 to 1e4; T_ratio 0-5 (am: > 1, a size cut
#: near 1.2-1.5); responses -4..4 (the am response is ~2x a reduced-shear one); mfrac 0-1.
EDGES = {
    "s2n": np.logspace(-1, 4, 51),
    "T_ratio": np.linspace(0.0, 5.0, 51),
    "R11": np.linspace(-4.0, 4.0, 81),
    "R22": np.linspace(-4.0, 4.0, 81),
    "mfrac": np.linspace(0.0, 1.0, 21),
}
#: catalog columns a report reads
REPORT_COLUMNS = ["flags", "mfrac", "patch", "s2n_noshear", "T_ratio_noshear",
                  "e1_1p", "e1_1m", "e2_2p", "e2_2m", *[f"flags_{t}" for t in TYPES]]


class RunReport:
    """Mergeable counts and histograms of a catalog; build with :meth:`from_table`."""

    def __init__(self, dataset: xr.Dataset):
        if "flag_bits" not in dataset or "npatch" not in dataset.attrs:
            raise ValueError("not a RunReport dataset")
        self._ds = dataset

    @classmethod
    def empty(cls, npatch: int, missing: int = 0) -> RunReport:
        """The zero report (``missing`` counts parts that are not there)."""
        table = {name: np.zeros(0) for name in REPORT_COLUMNS}
        for name in ("flags", "patch", *[f"flags_{t}" for t in TYPES]):
            table[name] = np.zeros(0, dtype=np.int64)
        out = cls.from_table(table, 0.01, npatch)
        out._ds["parts"] = np.int64(0)
        out._ds["missing_parts"] = np.int64(missing)
        return out

    @classmethod
    def from_table(cls, table, step: float, npatch: int, resumed: bool = False) -> RunReport:
        """Counts and histograms of one measured table (one catalog part).

        Parameters
        ----------
        table : pyarrow.Table, RecordBatch, DataFrame or dict of arrays
            With :data:`REPORT_COLUMNS`.
        step : float
            Metacal step (per-object ``R = (e+ - e-) / (2 step)``).
        npatch : int
            Patches are ``patch mod npatch``.
        resumed : bool
            The part was read back from a previous run rather than measured now.
        """
        cols = as_columns(table)
        flags = {"object": cols["flags"].astype(np.int64)}
        any_type = np.zeros(cols.nrows, dtype=np.int64)
        for t in TYPES:
            flags[t] = cols[f"flags_{t}"].astype(np.int64)
            any_type |= flags[t]
        flags["any"] = any_type
        bits = np.int64(1) << np.arange(NBITS, dtype=np.int64)
        flag_bits = np.stack([np.count_nonzero(flags[f][:, None] & bits, axis=0)
                              for f in FTYPES]).astype(np.int64)
        n_flagged = np.array([np.count_nonzero(flags[f]) for f in FTYPES], dtype=np.int64)

        ok = flags["noshear"] == 0
        values = {
            "s2n": np.where(ok, cols["s2n_noshear"], np.nan),
            "T_ratio": np.where(ok, cols["T_ratio_noshear"], np.nan),
            "R11": (cols["e1_1p"] - cols["e1_1m"]) / (2 * step),
            "R22": (cols["e2_2p"] - cols["e2_2m"]) / (2 * step),
            "mfrac": cols["mfrac"],
        }
        data = {"nobj": ((), np.int64(cols.nrows)), "parts": ((), np.int64(1)),
                "resumed_parts": ((), np.int64(resumed)), "missing_parts": ((), np.int64(0)),
                "flag_bits": (("ftype", "bit"), flag_bits),
                "n_flagged": (("ftype",), n_flagged)}
        coords = {"ftype": np.array(FTYPES, dtype=object), "bit": np.arange(NBITS),
                  "patch": np.arange(npatch)}
        for q, edges in EDGES.items():
            v = np.asarray(values[q], dtype=np.float64)
            fin = np.isfinite(v)
            idx = np.searchsorted(edges, v[fin], side="right")  # 0: below, len: above
            data[f"hist_{q}"] = ((f"{q}_bin",), np.bincount(idx, minlength=len(edges) + 1))
            data[f"sum_{q}"] = ((), float(v[fin].sum()))
            data[f"n_{q}"] = ((), np.int64(fin.sum()))
            coords[f"{q}_edge"] = ((f"{q}_bin",), np.append(edges, np.inf))
        patch = cols["patch"].astype(np.int64) % npatch
        data["patch_count"] = (("patch",), np.bincount(patch, minlength=npatch).astype(np.int64))
        return cls(xr.Dataset(data, coords=cached_coords(coords),
                              attrs={"npatch": int(npatch)}))

    @property
    def dataset(self) -> xr.Dataset:
        """The underlying :class:`xarray.Dataset`."""
        return self._ds

    def __add__(self, other) -> RunReport:
        if isinstance(other, int) and other == 0:
            return self
        if not isinstance(other, RunReport):
            return NotImplemented
        if other._ds.attrs["npatch"] != self._ds.attrs["npatch"]:
            raise ValueError("cannot add reports with different npatch")
        out = add_aligned(self._ds, other._ds)
        if out is None:
            out = self._ds + other._ds
        out.attrs = dict(self._ds.attrs)
        return RunReport(out)

    __radd__ = __add__

    def flag_counts(self) -> dict:
        """``total``, ``flagged`` (object flags), ``flagged_any_type`` and, for each named bit
        set on some type, the number of objects with it (the run summary's flag counts)."""
        ds = self._ds
        out = {"total": int(ds["nobj"]), "flagged": int(ds["n_flagged"].sel(ftype="object")),
               "flagged_any_type": int(ds["n_flagged"].sel(ftype="any"))}
        counts = ds["flag_bits"].sel(ftype="any").values
        for bit in np.flatnonzero(counts):
            out[FLAG_NAMES.get(1 << int(bit), f"BIT{bit}")] = int(counts[bit])
        return out

    def count_parts(self) -> dict:
        """``{"parts", "resumed_parts", "missing_parts"}`` as ints."""
        return {k: int(self._ds[k]) for k in ("parts", "resumed_parts", "missing_parts")}

    def histogram(self, q: str) -> tuple[np.ndarray, np.ndarray]:
        """``(edges, counts)`` of quantity ``q`` without the under/overflow bins."""
        counts = self._ds[f"hist_{q}"].values
        return EDGES[q], counts[1:-1]

    def mean(self, q: str) -> float:
        """Mean of the finite values of ``q``."""
        n = int(self._ds[f"n_{q}"])
        return float(self._ds[f"sum_{q}"]) / n if n else float("nan")

    def count(self, q: str) -> int:
        """Number of finite values of ``q``."""
        return int(self._ds[f"n_{q}"])
