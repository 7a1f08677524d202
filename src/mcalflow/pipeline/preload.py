"""Imported by every LocalCluster worker as it starts (Dask's ``preload``), and once by
the server the workers fork from (:func:`mcalflow.pipeline.cluster.start_worker_server`).

The imports of the graph (numba kernels' modules, xarray, pyarrow) and the engine's
tables (read from the disk cache; GalSim is imported only to make them the first time)
take ~1-2 s of CPU per process. Done at start, they overlap with the driver's
planning instead of delaying each worker's first task. In the server, when asked
(:data:`~mcalflow.pipeline.cluster.WORKER_SERVER_ENV`), the kernels a MEDS input
measures with are loaded too (:func:`~mcalflow.pipeline.warmup.warm_typical_kernels`,
~0.35 s), so every forked worker starts with them.
"""

import atexit
import os
import sys

from mcalflow.metacal.engine_fourier import load_tables
from mcalflow.pipeline import graph  # noqa: F401  (imported for its side effect)
from mcalflow.pipeline.cluster import WORKER_SERVER_ENV

load_tables()


def _leave() -> None:
    """The server's last exit handler: leave without the interpreter's teardown (~0.5 s
    with these modules), during which it would still hold the driver's stdout and
    stderr (a caller reading them to the end waits for it); it has nothing to write."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


# set only in the server's environment; its forked workers inherit the variable but not
# a fresh import of this module, and leave with os._exit anyway
if os.environ.get(WORKER_SERVER_ENV):
    if os.environ[WORKER_SERVER_ENV] == "warm":
        from mcalflow.pipeline.warmup import warm_typical_kernels

        warm_typical_kernels()
    atexit.register(_leave)
