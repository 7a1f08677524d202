"""Coordinates of the sums' Datasets, built once per layout and reused.

Every catalog part makes a ShearSums and a RunReport; building their coordinates from
scratch (pandas indexes over object arrays of cut and type labels) cost more than the
sums themselves (~20 ms of ~30 ms per 500-object part). The labels depend only on the
cuts, the patches and the halves, so the indexed coordinates are cached and passed to
``xr.Dataset`` as a ready ``xr.Coordinates``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from mcalflow._xr import xr


def cached_coords(coords: dict) -> xr.Coordinates:
    """``xr.Coordinates`` of ``coords`` (as ``xr.Dataset`` takes them), built once per
    distinct content.

    Parameters
    ----------
    coords : dict
        ``{name: values}`` for dimension coordinates, or ``{name: (dims, values)}``;
        values are 1-d.
    """
    key = []
    for name, value in coords.items():
        dims, values = value if isinstance(value, tuple) else ((name,), value)
        arr = np.asarray(values)
        key.append((name, tuple(dims), arr.dtype.str, tuple(arr.tolist())))
    return _build(tuple(key))


@lru_cache(maxsize=256)
def _build(key: tuple) -> xr.Coordinates:
    coords = {name: (dims, np.array(values, dtype=np.dtype(dtype)))
              for name, dims, dtype, values in key}
    return xr.Coordinates(coords)


def add_aligned(a: xr.Dataset, b: xr.Dataset) -> xr.Dataset | None:
    """``a + b`` variable by variable when both have the same coordinates, else None.

    The sums of a run's parts share one layout, so adding them needs no alignment:
    adding the arrays under the first Dataset's coordinates gives the same numbers as
    ``xr.align`` and ``+`` (elementwise), ~20x faster, which matters where a driver adds
    every task's sums as they land. Attributes are those of ``a``.
    """
    if a.sizes != b.sizes or a.data_vars.keys() != b.data_vars.keys():
        return None
    if a.indexes.keys() != b.indexes.keys():
        return None
    if not all(index.equals(b.indexes[name]) for name, index in a.indexes.items()):
        return None
    data = {}
    va, vb = a.variables, b.variables  # Variables: a DataArray per name costs ~40 us
    for name in a.data_vars:
        x, y = va[name], vb[name]
        if x.dims != y.dims:
            return None
        data[name] = x.values + y.values
    return a.copy(data=data)
