"""Reductions of catalogs to ShearSums: a Dask ``Bag.reduction`` pair and a Parquet reader.

``bag.reduction(*reduction(cuts, patch="patch"))`` turns a bag of measurement tables
into one ShearSums by a tree of ``+``; :func:`reduce_parquet` does the same for a
Parquet catalog on disk, batch by batch, reading only the needed columns.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from functools import partial, reduce
from pathlib import Path

import numpy as np

from mcalflow.stats.sums import DEFAULT_CUTS, ShearSums, required_columns


def perpartition(
    items: Iterable,
    cuts=DEFAULT_CUTS,
    patch=None,
    weight=None,
    step: float = 0.01,
    half=None,
    npatch: int | None = None,
    assoc: Sequence[str] = (),
) -> ShearSums:
    """Sum one partition: an iterable of pyarrow Tables/RecordBatches or dicts of arrays.

    A single table (not wrapped in a list) is accepted too. An empty partition gives
    zero sums. Keyword arguments are those of :meth:`ShearSums.from_table`.
    """
    if hasattr(items, "num_rows") or isinstance(items, dict) or hasattr(items, "iloc"):
        items = [items]
    kw = dict(
        cuts=cuts, patch=patch, weight=weight, step=step, half=half, npatch=npatch, assoc=assoc
    )
    out = ShearSums.empty(cuts, step=step, half=half is not None, npatch=npatch, assoc=assoc)
    for item in items:
        out = out + ShearSums.from_table(item, **kw)
    return out


def aggregate(sums: Iterable[ShearSums]) -> ShearSums:
    """Add ShearSums (the aggregate of ``Bag.reduction``)."""
    sums = list(sums)
    if not sums:
        raise ValueError("nothing to aggregate")
    return reduce(lambda a, b: a + b, sums)


def reduction(cuts=DEFAULT_CUTS, **kwargs) -> tuple[Callable, Callable]:
    """``(perpartition, aggregate)`` bound to ``cuts`` and from_table keywords.

    Example: ``sums = bag.reduction(*reduction(cuts, patch="patch")).compute()``.
    """
    return partial(perpartition, cuts=cuts, **kwargs), aggregate


def reduce_parquet(
    paths_or_dir: str | Path | Sequence[str | Path],
    cuts=DEFAULT_CUTS,
    patch: str | None = "patch",
    weight: str | None = None,
    step: float = 0.01,
    half: str | None = None,
    npatch: int | None = None,
    assoc: Sequence[str] = (),
    batch_size: int = 1_000_000,
) -> ShearSums:
    """Reduce a Parquet catalog to ShearSums in bounded memory.

    Reads with the pyarrow dataset API, batch by batch (at most ``batch_size`` rows
    in memory), loading only the columns the cuts, shapes, patch, weight, half and
    assoc need.

    Parameters
    ----------
    paths_or_dir : path, directory or list of paths
        Parquet file(s) or a directory of them.
    cuts, patch, weight, step, half, npatch, assoc
        As in :meth:`ShearSums.from_table`; ``patch``, ``weight`` and ``half`` must be
        column names (or None; ``half`` may also be ``"plus"``/``"minus"``).
    batch_size : int
        Maximum rows per batch.
    """
    import pyarrow.dataset as pads

    for name, arg in (("patch", patch), ("weight", weight), ("half", half)):
        if arg is not None and not isinstance(arg, str):
            raise TypeError(f"{name} must be a column name for reduce_parquet")
    source = (
        [str(p) for p in paths_or_dir]
        if isinstance(paths_or_dir, list | tuple)
        else (str(paths_or_dir))
    )
    dataset = pads.dataset(source, format="parquet")
    columns = required_columns(cuts, patch=patch, weight=weight, half=half, assoc=assoc)
    missing = sorted(set(columns) - set(dataset.schema.names))
    if missing:
        raise ValueError(f"catalog lacks columns {missing} needed by the cuts/sums")
    kw = dict(
        cuts=cuts, patch=patch, weight=weight, step=step, half=half, npatch=npatch, assoc=assoc
    )
    out = ShearSums.empty(cuts, step=step, half=half is not None, npatch=npatch, assoc=assoc)
    for batch in dataset.to_batches(columns=columns, batch_size=batch_size):
        if batch.num_rows:
            out = out + ShearSums.from_table(batch, **kw)
    return out


def chunked(table: dict[str, np.ndarray], size: int):
    """Yield row slices of a dict-of-arrays table (helper for tests and benchmarks)."""
    n = len(next(iter(table.values())))
    for start in range(0, n, size):
        yield {k: v[start : start + size] for k, v in table.items()}
