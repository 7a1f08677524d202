"""ShearSums: the metacal shear statistics of a catalog as mergeable plain sums.

Every variable is a sum over objects, so merging two ShearSums is ``+`` (associative
and commutative) and every estimate (means, responses, shear, jackknife errors) is a
function of the sums alone (DESIGN.md section 2).

Dataset layout (``half`` only for paired simulations, values ``"plus"``, ``"minus"``)::

    n        [half, patch, cut, type]        sum w        over S_t & valid_noshear
    nobj     [half, patch, cut, type]        number       over S_t & valid_noshear
    w2       [half, patch, cut, type]        sum w^2      over S_t & valid_noshear
    e_sel    [half, patch, cut, type, comp]  sum w e^ns   over S_t & valid_noshear
    ee_sel   [half, patch, cut, type, comp]  sum w (e^ns)^2 over S_t & valid_noshear
    n_resp   [half, patch, cut, type]        sum w        over S_ns & valid_t
    e_resp   [half, patch, cut, type, comp]  sum w e^t    over S_ns & valid_t
    assoc_rwx, assoc_rw, assoc_wx, assoc_w  [half, patch, cut, assoc]
             sum w Rbar x, sum w Rbar, sum w x, sum w over S_ns & finite (Rbar, x, w)

``S_t`` is the cut evaluated with type t's quantities. ``valid_t`` means e1_t, e2_t
and the weight are finite: objects with a non-finite shape for a type are left out of
the sums that use that type's shape, so a NaN never poisons a sum (flags themselves
are handled by cuts such as ``flags == 0``). ``Rbar = (R11 + R22) / 2`` is the
per-object response used to weight associated columns (paper section 5).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import dask
import numpy as np

from mcalflow._xr import xr
from mcalflow.config import TYPES
from mcalflow.stats.accumulate import COMP_VARS, TYPE_VARS, accumulate
from mcalflow.stats.coords import add_aligned, cached_coords
from mcalflow.stats.cuts import cut_columns, parse_cuts
from mcalflow.stats.table import as_columns

COMPS = ("e1", "e2")
HALVES = ("plus", "minus")
DEFAULT_CUTS = ("flags == 0", "s2n > 10 & T_ratio > 0.5 & flags == 0")
FORMAT_VERSION = 1


class ShearSums:
    """Mergeable metacal shear sums over patches, cuts and types.

    Build with :meth:`from_table`, merge with ``+``, estimate with :meth:`estimate`.
    The wrapped :class:`xarray.Dataset` is available as :attr:`dataset`.
    """

    def __init__(self, dataset: xr.Dataset):
        missing = [v for v in (*TYPE_VARS, *COMP_VARS) if v not in dataset]
        if missing or "step" not in dataset.attrs:
            raise ValueError(f"not a ShearSums dataset: missing {missing or ['attrs.step']}")
        self._ds = dataset

    # --- construction ---------------------------------------------------------
    @classmethod
    def from_table(
        cls,
        table,
        cuts=DEFAULT_CUTS,
        patch=None,
        weight=None,
        step: float = 0.01,
        half=None,
        npatch: int | None = None,
        assoc: Sequence[str] = (),
    ) -> ShearSums:
        """Sum a measurement table.

        Parameters
        ----------
        table : pyarrow.Table, pyarrow.RecordBatch, pandas.DataFrame or dict of arrays
            Catalog with ``e1_{t}``, ``e2_{t}`` for every type and the cut columns.
        cuts : str or sequence of str
            Cut expressions (:mod:`mcalflow.stats.cuts`); ``"all"`` for no cut.
        patch : str, array of int or None
            Jackknife patch per object (column name or array); None puts all in patch 0.
        weight : str, array or None
            Per-object weight; None for unit weights.
        step : float
            Metacal shear step (Delta gamma = 2 step); stored in the attrs.
        half : str, array or None
            For paired simulations: ``"plus"``/``"minus"`` for the whole table, or a
            column name / array of those strings (or +1/-1). Adds a ``half`` dim.
        npatch : int, optional
            Fix the patch coordinate to ``0..npatch-1`` (patches must lie in range);
            otherwise it holds the patch values present.
        assoc : sequence of str
            Associated columns (e.g. redshift) to sum for response-weighted means.
        """
        cols = as_columns(table)
        cutlist = parse_cuts(cuts)
        nrows = cols.nrows
        w = _per_object(cols, weight, nrows, "weight", default=1.0).astype(np.float64)
        pidx, patches = _patch_index(cols, patch, nrows, npatch)
        hidx = None if half is None else _half_index(cols, half, nrows)
        npt = len(patches)
        nbin = npt * (1 if hidx is None else 2)
        index = pidx if hidx is None else hidx * npt + pidx

        data = accumulate(cols, cutlist, index, nbin, w, step, assoc)
        data["nobj"] = (data["nobj"][0], np.rint(data["nobj"][1]).astype(np.int64))
        if hidx is not None:  # bins are half-major: split the leading axis
            data = {
                v: (("half", *dims), arr.reshape(2, npt, *arr.shape[1:]))
                for v, (dims, arr) in data.items()
            }
        coords = {
            "patch": np.asarray(patches, dtype=np.int64),
            "cut": np.array([c.label for c in cutlist], dtype=object),
            "type": np.array(TYPES, dtype=object),
            "comp": np.array(COMPS, dtype=object),
        }
        if hidx is not None:
            coords["half"] = np.array(HALVES, dtype=object)
        if assoc:
            coords["assoc"] = np.array(list(assoc), dtype=object)
        attrs = {"step": float(step), "format_version": FORMAT_VERSION}
        return cls(xr.Dataset(data, coords=cached_coords(coords), attrs=attrs))

    @classmethod
    def empty(
        cls,
        cuts=DEFAULT_CUTS,
        step: float = 0.01,
        half: bool = False,
        npatch: int | None = None,
        assoc: Sequence[str] = (),
    ) -> ShearSums:
        """Zero sums (no patches, or ``npatch`` zero patches): the identity of ``+``."""
        table = {f"{q}_{t}": np.zeros(0) for t in TYPES for q in ("e1", "e2")}
        for name in cut_columns(cuts):
            table.setdefault(name, np.zeros(0))
        for name in assoc:
            table.setdefault(name, np.zeros(0))
        return cls.from_table(
            table,
            cuts,
            patch=np.zeros(0, dtype=np.int64),
            step=step,
            half="plus" if half else None,
            npatch=npatch,
            assoc=assoc,
        )

    # --- properties -------------------------------------------------------------
    @property
    def dataset(self) -> xr.Dataset:
        """The underlying :class:`xarray.Dataset` of sums."""
        return self._ds

    @property
    def step(self) -> float:
        """Metacal shear step (Delta gamma = 2 step)."""
        return float(self._ds.attrs["step"])

    @property
    def cuts(self) -> list[str]:
        """Cut labels, in order."""
        return [str(c) for c in self._ds["cut"].values]

    @property
    def patches(self) -> np.ndarray:
        """Patch coordinate values."""
        return self._ds["patch"].values

    @property
    def has_half(self) -> bool:
        """True for paired-simulation sums with a ``half`` dim."""
        return "half" in self._ds.dims

    @property
    def assoc(self) -> list[str]:
        """Associated columns summed for response-weighted means."""
        return [str(a) for a in self._ds["assoc"].values] if "assoc" in self._ds.dims else []

    @property
    def nbytes(self) -> int:
        """Size of the sums in bytes (independent of the number of objects)."""
        return int(self._ds.nbytes)

    def sel_cut(self, cut: str | Sequence[str]) -> ShearSums:
        """Sums restricted to one cut or a list of cuts (by label)."""
        cuts = [cut] if isinstance(cut, str) else list(cut)
        return ShearSums(self._ds.sel(cut=cuts))

    # --- merging ----------------------------------------------------------------
    def __add__(self, other) -> ShearSums:
        if isinstance(other, int) and other == 0:  # so sum() works
            return self
        if not isinstance(other, ShearSums):
            return NotImplemented
        _check_compatible(self, other)
        out = None
        if self._ds.indexes["patch"].is_monotonic_increasing:
            out = add_aligned(self._ds, other._ds)
        if out is None:  # other patches: align them (absent patches are zero sums)
            a, b = xr.align(self._ds, other._ds, join="outer", fill_value=0)
            out = (a + b).sortby("patch")
        out.attrs = dict(self._ds.attrs)
        return ShearSums(out)

    __radd__ = __add__

    def __eq__(self, other) -> bool:
        return isinstance(other, ShearSums) and self._ds.identical(other._ds)

    __hash__ = None  # mutable container semantics

    def __repr__(self) -> str:
        return (
            f"ShearSums(cuts={self.cuts}, npatch={len(self.patches)}, step={self.step}, "
            f"half={self.has_half}, N={int(self.count_total())})"
        )

    def count_total(self) -> int:
        """Number of objects with a finite noshear shape (any cut: the first)."""
        return int(self._ds["nobj"].isel(cut=0).sel(type="noshear").sum())

    # --- io -----------------------------------------------------------------------
    def to_netcdf(self, path: str | Path | None = None) -> bytes | None:
        """Write to a netCDF4 file (h5netcdf engine), or return its bytes when no path.

        The bytes let a caller write the file atomically with plain ``write`` calls, so
        a full disk is an ``OSError`` rather than a crash inside HDF5.
        """
        ds = self._ds.copy()
        for name in ("cut", "type", "comp", "half", "assoc"):
            if name in ds.coords:
                ds[name] = ds[name].astype(str)
        if path is None:
            # in memory, nothing to schedule; under a distributed client xarray would
            # otherwise ask the scheduler for a write lock named by the BytesIO object
            with dask.config.set(scheduler="synchronous"):
                return bytes(ds.to_netcdf(engine="h5netcdf"))
        ds.to_netcdf(path, engine="h5netcdf")
        return None

    @classmethod
    def open(cls, path: str | Path) -> ShearSums:
        """Read sums written by :meth:`to_netcdf` (loaded into memory)."""
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            ds = ds.load()
        for name in ("cut", "type", "comp", "half", "assoc"):
            if name in ds.coords:
                ds[name] = ds[name].values.astype(object)
        return cls(ds)

    # --- estimates -------------------------------------------------------------
    def estimate(self, correct_selection: bool = True):
        """Per-cut shear estimate with jackknife errors (see :func:`estimate.estimate`)."""
        from mcalflow.stats.estimate import estimate  # a cycle: estimate imports this module

        return estimate(self, correct_selection=correct_selection)

    def format_table(self, correct_selection: bool = True) -> str:
        """The estimate table as a printable string (for the CLI)."""
        from mcalflow.stats.estimate import format_table  # a cycle, as in estimate()

        return format_table(self.estimate(correct_selection=correct_selection))


def required_columns(
    cuts=DEFAULT_CUTS, patch=None, weight=None, half=None, assoc: Sequence[str] = ()
) -> list[str]:
    """Columns :meth:`ShearSums.from_table` reads, so readers can load only those."""
    out = set(cut_columns(cuts))
    out.update(f"{q}_{t}" for t in TYPES for q in ("e1", "e2"))
    for arg in (patch, weight, half):
        if isinstance(arg, str) and arg not in HALVES:
            out.add(arg)
    out.update(assoc)
    return sorted(out)


def _check_compatible(a: ShearSums, b: ShearSums) -> None:
    if a.step != b.step:
        raise ValueError(f"cannot add ShearSums with different steps {a.step} and {b.step}")
    if a.cuts != b.cuts:
        raise ValueError(f"cannot add ShearSums with different cuts {a.cuts} and {b.cuts}")
    if a.has_half != b.has_half:
        raise ValueError("cannot add paired (half) and unpaired ShearSums")
    if a.assoc != b.assoc:
        raise ValueError(f"cannot add ShearSums with different assoc {a.assoc} and {b.assoc}")
    if set(a.dataset.data_vars) != set(b.dataset.data_vars):
        raise ValueError("cannot add ShearSums with different variables")


def _per_object(cols, spec, nrows: int, what: str, default=None) -> np.ndarray:
    if spec is None:
        return np.full(nrows, default)
    arr = cols[spec] if isinstance(spec, str) else np.asarray(spec)
    arr = np.broadcast_to(arr, (nrows,)) if np.ndim(arr) == 0 else arr
    if arr.shape != (nrows,):
        raise ValueError(f"{what} has shape {arr.shape}, expected ({nrows},)")
    return arr


def _patch_index(cols, patch, nrows: int, npatch: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Bin index per object and the patch coordinate values."""
    values = _per_object(cols, patch, nrows, "patch", default=0)
    if not np.issubdtype(values.dtype, np.integer):
        if not np.all(np.isfinite(values)) or np.any(values != np.round(values)):
            raise ValueError("patch values must be integers")
        values = values.astype(np.int64)
    if npatch is not None:
        if nrows and (values.min() < 0 or values.max() >= npatch):
            raise ValueError(
                f"patch values must be in [0, {npatch}) (got {values.min()}..{values.max()})"
            )
        return values.astype(np.intp), np.arange(npatch)
    if patch is None:
        return np.zeros(nrows, dtype=np.intp), np.zeros(1, dtype=np.int64)
    uniq, inv = np.unique(values, return_inverse=True)
    return inv.astype(np.intp).ravel(), uniq


def _half_index(cols, half, nrows: int) -> np.ndarray:
    if isinstance(half, str) and half in HALVES:
        return np.full(nrows, HALVES.index(half), dtype=np.intp)
    arr = _per_object(cols, half, nrows, "half")
    if arr.dtype.kind in "OUS":
        arr = arr.astype(str)
        bad = set(np.unique(arr)) - set(HALVES)
        if bad:
            raise ValueError(f"half values must be {list(HALVES)} (got {sorted(bad)})")
        return (arr == "minus").astype(np.intp)
    if not np.all(np.isin(arr, (1, -1))):
        raise ValueError("numeric half values must be +1 (plus) or -1 (minus)")
    return (arr == -1).astype(np.intp)
