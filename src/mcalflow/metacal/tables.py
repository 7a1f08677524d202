"""Tables the engine computes once and keeps on disk between processes.

GalSim's Lanczos transform is the only thing the measurement needs from GalSim, and
importing GalSim costs ~0.5 s of CPU in every process (driver and each worker). The
table is a pure function of its parameters and GalSim's version, so it is written once
to the user's cache directory (``$MCALFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/mcalflow``,
else ``~/.cache/mcalflow``) and read back bit for bit; a missing, unwritable or damaged
cache only means computing it again.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import numpy as np


def cache_dir() -> Path:
    """Where the tables are kept (not created here)."""
    if os.environ.get("MCALFLOW_CACHE_DIR"):
        return Path(os.environ["MCALFLOW_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mcalflow"


def galsim_version() -> str:
    """GalSim's installed version, without importing GalSim."""
    try:
        return metadata.version("galsim")
    except metadata.PackageNotFoundError:  # pragma: no cover - GalSim is a dependency
        import galsim  # only here: importing GalSim is what the cache saves

        return galsim.__version__


def cached_table(name: str, make: Callable[[], np.ndarray]) -> np.ndarray:
    """The float64 array ``make()`` returns, from the disk cache when it is there.

    Parameters
    ----------
    name : str
        File stem; it must encode every parameter the table depends on (the GalSim
        version is added here).
    make : callable
        Computes the table (1-d float64).

    Returns
    -------
    ndarray
        Equal bit for bit to ``make()``.
    """
    path = cache_dir() / f"{name}-galsim{galsim_version()}.npy"
    try:
        table = np.load(path, allow_pickle=False)
        if table.dtype == np.float64 and table.ndim == 1 and np.isfinite(table).all():
            return table
    except (OSError, ValueError):
        pass  # absent or damaged: compute it again
    table = np.ascontiguousarray(make(), dtype=np.float64)
    try:  # atomic: a process reading meanwhile sees the old file or the whole new one
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.save(f, table)
            os.replace(tmp, path)
        except OSError:
            os.unlink(tmp)
            raise
    except OSError:
        pass  # a read-only home: keep computing per process
    return table
