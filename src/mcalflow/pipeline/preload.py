"""Imported by every LocalCluster worker as it starts (Dask's ``preload``), and once by
the server the workers fork from (:func:`mcalflow.pipeline.cluster.start_worker_server`).

The imports of the graph (numba kernels' modules, xarray, pyarrow) and the engine's
tables (read from the disk cache; GalSim is imported only to make them the first time)
take ~1-2 s of CPU per process. Done at start, they overlap with the driver's
planning instead of delaying each worker's first task. In the server, asked by
:data:`~mcalflow.pipeline.cluster.WORKER_WARM_ENV`, the kernels a MEDS input measures
with are loaded too (:func:`~mcalflow.pipeline.warmup.warm_typical_kernels`, ~0.35 s),
so every forked worker starts with them.
"""

import os

from mcalflow.metacal.engine_fourier import load_tables
from mcalflow.pipeline import graph  # noqa: F401  (imported for its side effect)
from mcalflow.pipeline.cluster import WORKER_WARM_ENV

load_tables()
if os.environ.get(WORKER_WARM_ENV) == "1":
    from mcalflow.pipeline.warmup import warm_typical_kernels

    warm_typical_kernels()
