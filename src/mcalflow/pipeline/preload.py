"""Imported by every LocalCluster worker as it starts (Dask's ``preload``).

The imports of the graph (numba kernels' modules, xarray, pyarrow) and the engine's
tables (read from the disk cache; GalSim is imported only to make them the first time)
take ~1-2 s of CPU per worker. Done at start, they overlap with the
driver's planning instead of delaying each worker's first task.
"""

from mcalflow.metacal.engine_fourier import load_tables
from mcalflow.pipeline import graph  # noqa: F401  (imported for its side effect)

load_tables()
