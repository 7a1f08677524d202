"""The one protocol every stamp reader follows.

Readers are small, picklable objects that hold only a path (or arrays) and open
their backing store inside :meth:`read_batch`, so a Dask task can be shipped to any
worker and read just its own index range.
"""

from __future__ import annotations

import os
from typing import Protocol, runtime_checkable

from mcalflow.stamps import StampBatch


@runtime_checkable
class StampSource(Protocol):
    """Anything that yields :class:`StampBatch` slices by object index."""

    @property
    def name(self) -> str:
        """Short, stable name of the input (used to name catalog parts)."""
        ...

    def __len__(self) -> int:
        """Number of objects."""
        ...

    def read_batch(self, start: int, stop: int) -> StampBatch:
        """Objects ``start <= i < stop`` as one validated batch."""
        ...

    @property
    def has_patch(self) -> bool:
        """Whether the input carries its own jackknife ``patch`` per object."""
        ...

    def positions(self, rows=None) -> tuple:
        """``(ra, dec, has_patch)`` of the objects ``rows`` (default all), without pixels."""
        ...


def has_rows(source) -> bool:
    """Whether ``source`` gives catalog rows itself (``read_table(start, stop)``, e.g. the
    analytic toy model) instead of stamps to measure."""
    return callable(getattr(source, "read_table", None))


def check_range(start: int, stop: int, n: int, name: str) -> tuple[int, int]:
    """Validate a half-open object range against ``n`` objects.

    Returns
    -------
    (int, int)
        ``start, stop`` as plain ints.

    Raises
    ------
    IndexError
        If the range is empty, reversed or outside ``[0, n]``.
    """
    start, stop = int(start), int(stop)
    if not 0 <= start < stop <= n:
        raise IndexError(f"{name}: object range [{start}, {stop}) is empty or outside [0, {n})")
    return start, stop


def input_stem(path: str) -> str:
    """File name without directory and known stamp-file suffixes."""
    base = os.path.basename(os.path.normpath(str(path)))
    for suffix in (".fits.fz", ".fits.gz", ".fits", ".fit", ".zarr"):
        if base.lower().endswith(suffix):
            return base[: -len(suffix)]
    return base
