"""Turn what the user typed into stamp sources: path expansion and format sniffing."""

from __future__ import annotations

import glob
import hashlib
import os
from collections.abc import Iterable

import numpy as np

from mcalflow.errors import InputError, InputNotFoundError
from mcalflow.io.meds import MEDSFile
from mcalflow.io.protocol import StampSource, check_range
from mcalflow.io.zarr_store import ZarrStamps
from mcalflow.stamps import StampBatch

_GLOB_CHARS = set("*?[")
_ZARR_MARKERS = ("zarr.json", ".zgroup", ".zattrs", ".zmetadata")


class InMemoryStamps:
    """An in-memory StampBatch behind the reader protocol (tests, small simulations).

    Parameters
    ----------
    batch : StampBatch
        All objects.
    name : str
        Name used for catalog parts.
    """

    def __init__(self, batch: StampBatch, name: str = "memory"):
        self.batch = batch
        self._name = name

    @property
    def name(self) -> str:
        return self._name

    def __len__(self) -> int:
        return len(self.batch)

    def __repr__(self) -> str:
        return f"InMemoryStamps({self._name!r}, n={len(self)})"

    def fingerprint(self) -> dict:
        """Content fingerprint (a hash of every array), as for files."""
        h = hashlib.blake2b(digest_size=16)
        for name in self.batch.__dataclass_fields__:
            value = getattr(self.batch, name)
            if value is not None:
                h.update(name.encode())
                h.update(np.ascontiguousarray(value).tobytes())
        return {"size": len(self), "mtime_ns": 0, "hash": h.hexdigest()}

    @property
    def has_patch(self) -> bool:
        """Whether the batch carries its own patches."""
        return self.batch.patch is not None

    def positions(self, rows=None):
        """``(ra, dec, has_patch)`` of objects ``rows`` (default all; None where absent)."""
        ra, dec = self.batch.ra, self.batch.dec
        if rows is not None and ra is not None:
            ra, dec = ra[rows], dec[rows]
        return ra, dec, self.has_patch

    def read_batch(self, start: int, stop: int) -> StampBatch:
        """Objects ``start <= i < stop`` (a copy; the stored batch is never shared)."""
        start, stop = check_range(start, stop, len(self), self._name)
        return self.batch.subset(slice(start, stop))


def expand_inputs(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> list[str]:
    """Expand paths and glob patterns into a sorted, duplicate-free list of inputs.

    Parameters
    ----------
    paths : str, os.PathLike or iterable of them
        Files, Zarr directories or glob patterns (``"data/*.fits"``).

    Returns
    -------
    list of str
        Sorted, so partitions and catalog part names do not depend on the file system.

    Raises
    ------
    FileNotFoundError
        Naming the first pattern that matches nothing or path that does not exist.
    """
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    found: set[str] = set()
    for item in paths:
        item = os.fspath(item)
        if _GLOB_CHARS & set(item):
            matches = glob.glob(item)
            if not matches:
                raise InputNotFoundError(f"input pattern matched no files: {item}")
            found.update(os.path.normpath(m) for m in matches)
        elif os.path.exists(item):
            found.add(os.path.normpath(item))
        else:
            raise InputNotFoundError(f"input not found: {item}")
    return sorted(found)


def open_input(path: str | os.PathLike | StampSource,
               check_layout: bool = True) -> StampSource:
    """Open a MEDS file or Zarr stamp store, chosen by its content, not only its name.

    Parameters
    ----------
    path : str, os.PathLike or StampSource
        A FITS/MEDS file (``.fits``, ``.fits.fz``, ...), a Zarr store directory, or an
        already opened source (returned unchanged).
    check_layout : bool
        False: a MEDS file's headers only, its layout checked later
        (:meth:`MEDSFile.check_layout`, or the first read).

    Returns
    -------
    MEDSFile or ZarrStamps

    Raises
    ------
    FileNotFoundError
        If the path does not exist.
    InputError
        If the format is not recognised.
    """
    if isinstance(path, StampSource) and not isinstance(path, str | os.PathLike):
        return path
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputNotFoundError(f"input not found: {path}")
    if os.path.isdir(path):
        if any(os.path.exists(os.path.join(path, m)) for m in _ZARR_MARKERS):
            return ZarrStamps(path)
        raise InputError(f"{path}: directory is not a Zarr store (no zarr.json or .zgroup)")
    with open(path, "rb") as fh:
        head = fh.read(9)
    if head.startswith(b"SIMPLE  ="):
        return MEDSFile(path, check_layout=check_layout)  # plain or tile-compressed (.fits.fz) FITS
    if head.startswith(b"\x1f\x8b"):
        raise InputError(
            f"{path}: gzip-compressed file; FITS cannot be read lazily in slices from gzip, "
            "decompress it (or fpack it to .fits.fz) first"
        )
    raise InputError(f"{path}: unrecognised input format (expected a MEDS FITS file or Zarr store)")
