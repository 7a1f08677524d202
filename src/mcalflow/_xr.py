"""xarray, without importing ``dask.array`` for the sums' plain numpy arrays.

Every ``xr.Variable`` asks xarray whether its data is a dask array, and xarray answers by
importing ``dask.array`` whenever dask is installed (``pycompat.array_type("dask")``):
with scipy.sparse and scipy.fft, ~0.35 s of CPU in every process of a run (the driver,
the workers' server), though mcalflow never gives xarray a dask array. Here xarray's
answer is given by a class whose ``isinstance`` imports nothing: a dask array exists
only once ``dask.array`` has been imported, so the check looks at it then and only then.
The same answer for every object, so xarray behaves exactly as before (with dask arrays
too, tested). Should xarray's internals change, nothing is replaced and xarray imports
``dask.array`` as usual.

Modules of mcalflow import xarray as ``from mcalflow._xr import xr``.
"""

from __future__ import annotations

import sys

import xarray as xr

__all__ = ["xr"]


class _DaskArrayCheck(type):
    def __instancecheck__(cls, obj) -> bool:
        module = sys.modules.get("dask.array")
        return module is not None and isinstance(obj, module.Array)

    def __subclasscheck__(cls, sub) -> bool:
        module = sys.modules.get("dask.array")
        return module is not None and issubclass(sub, module.Array)


class LazyDaskArray(metaclass=_DaskArrayCheck):
    """Stands for ``dask.array.Array`` in isinstance checks, without importing it."""


def _answer_dask_lazily() -> bool:
    """Give xarray's duck-array cache a "dask" entry whose type is :class:`LazyDaskArray`.

    Returns True when the entry is ours (or was already there), False when xarray's
    internals are not the ones this knows (then nothing is changed).
    """
    try:
        import dask
        from packaging.version import Version
        from xarray.namedarray import pycompat
    except ImportError:  # no dask: xarray finds none either, nothing to spare
        return False
    cache = getattr(pycompat, "_cached_duck_array_modules", None)
    cls = getattr(pycompat, "DuckArrayModule", None)
    if not isinstance(cache, dict) or cls is None:
        return False
    if "dask" in cache:
        return True
    entry = object.__new__(cls)
    entry.module = dask
    entry.version = Version(dask.__version__)
    entry.type = (LazyDaskArray,)
    entry.available = True
    cache["dask"] = entry
    return True


LAZY_DASK = _answer_dask_lazily()
