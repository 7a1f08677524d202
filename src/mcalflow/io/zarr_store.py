"""Zarr stamp stores written and read through xarray.

Layout: one ``xarray.Dataset`` with variables ``image, weight, bmask, noise`` on
``(obj, y, x)``, ``psf`` on ``(obj, py, px)``, ``jacobian`` on ``(obj, uv, rowcol)``
(``jacobian.isel(uv=0, rowcol=1)`` is ``dudcol``; no string coordinate labels, as
zarr 3 warns that fixed-width strings have no v3 specification) and ``row0, col0, psf_row0,
psf_col0, id, ra, dec, patch`` on ``(obj,)``; every variable is chunked along ``obj``
only, so reading a range of objects touches whole chunks and nothing else.
``bmask, noise, ra, dec, patch`` are optional. Pixels keep their dtype (float64), so
round trips are exact.
"""

from __future__ import annotations

import os

import numpy as np

from mcalflow._xr import xr
from mcalflow.errors import InputNotFoundError, ZarrStoreError
from mcalflow.io.protocol import check_range, input_stem
from mcalflow.stamps import StampBatch

FORMAT_ATTR = "mcalflow_format"
FORMAT_VALUE = "stamps-v1"
REQUIRED_VARIABLES = ("image", "weight", "psf", "jacobian", "row0", "col0", "psf_row0",
                      "psf_col0", "id")
_OPTIONAL = ("bmask", "noise", "ra", "dec", "patch")


def batch_to_dataset(batch: StampBatch) -> xr.Dataset:
    """The StampBatch as an xarray Dataset in the stamp-store layout."""
    stamp = ("obj", "y", "x")
    data = {
        "image": (stamp, batch.image),
        "weight": (stamp, batch.weight),
        "psf": (("obj", "py", "px"), batch.psf),
        "jacobian": (("obj", "uv", "rowcol"), batch.jacobian),
        "row0": ("obj", batch.row0),
        "col0": ("obj", batch.col0),
        "psf_row0": ("obj", batch.psf_row0),
        "psf_col0": ("obj", batch.psf_col0),
        "id": ("obj", batch.ids),
    }
    for name in _OPTIONAL:
        value = getattr(batch, name)
        if value is not None:
            data[name] = (stamp if value.ndim == 3 else "obj", value)
    return xr.Dataset(data, attrs={FORMAT_ATTR: FORMAT_VALUE})


def write_zarr(
    path: str | os.PathLike,
    batch: StampBatch,
    chunk: int = 1000,
    *,
    append: bool = False,
    overwrite: bool = False,
) -> None:
    """Write a StampBatch to a Zarr stamp store.

    Parameters
    ----------
    path : str or os.PathLike
        Store directory.
    batch : StampBatch
        Objects to write.
    chunk : int
        Objects per chunk along ``obj``.
    append : bool
        Append the batch along ``obj`` to an existing store (write a large store in
        pieces); the chunk size of the existing store is kept.
    overwrite : bool
        Replace an existing store instead of raising :class:`FileExistsError`.
    """
    path = os.fspath(path)
    ds = batch_to_dataset(batch)
    if append:
        if not os.path.exists(path):
            raise InputNotFoundError(f"cannot append: Zarr store not found: {path}")
        ds.to_zarr(path, mode="a", append_dim="obj", consolidated=False)
        return
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    chunk = max(1, int(chunk))
    encoding = {
        name: {"chunks": (chunk,) + var.shape[1:]} for name, var in ds.data_vars.items()
    }
    ds.to_zarr(path, mode="w", encoding=encoding, consolidated=False)


class ZarrStamps:
    """Lazy, picklable reader of a Zarr stamp store (opens it inside each call).

    Parameters
    ----------
    path : str or os.PathLike
        Store directory.

    Raises
    ------
    FileNotFoundError
        If the store does not exist.
    ZarrStoreError
        If it cannot be opened or lacks a required variable.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        if not os.path.exists(self.path):
            raise InputNotFoundError(f"Zarr stamp store not found: {self.path}")
        ds = self._open()
        missing = [v for v in REQUIRED_VARIABLES if v not in ds.variables]
        if missing:
            raise ZarrStoreError(f"{self.path}: Zarr stamp store lacks variable(s) {missing}")
        self._n = int(ds.sizes["obj"])
        self._has_patch = "patch" in ds.variables

    def _open(self) -> xr.Dataset:
        try:
            return xr.open_zarr(self.path, consolidated=False)
        except Exception as err:  # zarr raises several unrelated types for a bad store
            raise ZarrStoreError(f"{self.path}: cannot open as a Zarr store: {err}") from err

    @property
    def name(self) -> str:
        """Store name without directory and ``.zarr`` suffix."""
        return input_stem(self.path)

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"ZarrStamps({self.path!r}, n={self._n})"

    @property
    def has_patch(self) -> bool:
        """Whether the store has a ``patch`` variable."""
        return self._has_patch

    def positions(self, rows=None) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
        """``(ra, dec, has_patch)`` of objects ``rows`` (default all; None where absent)."""
        ds = self._open()
        if "ra" not in ds.variables or "dec" not in ds.variables:
            return None, None, self._has_patch
        if rows is not None:
            ds = ds.isel(obj=np.asarray(rows, dtype=np.int64))
        return ds["ra"].values, ds["dec"].values, self._has_patch

    def read_batch(self, start: int, stop: int) -> StampBatch:
        """Objects ``start <= i < stop`` as a validated StampBatch."""
        start, stop = check_range(start, stop, self._n, self.path)
        ds = self._open().isel(obj=slice(start, stop)).load()

        def get(name):
            return ds[name].values if name in ds.variables else None

        return StampBatch.from_arrays(
            get("image"), get("weight"), get("psf"),
            jacobian=ds["jacobian"].transpose("obj", "uv", "rowcol").values,
            row0=get("row0"), col0=get("col0"), psf_row0=get("psf_row0"),
            psf_col0=get("psf_col0"), bmask=get("bmask"), ids=get("id"), noise=get("noise"),
            ra=get("ra"), dec=get("dec"), patch=get("patch"),
        )
