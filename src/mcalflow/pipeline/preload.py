"""Imported by every LocalCluster worker as it starts (Dask's ``preload``), and once by
the server the workers fork from (:func:`mcalflow.pipeline.cluster.start_worker_server`).

The imports of the graph (numba kernels' modules, xarray, pyarrow) and the engine's
tables (read from the disk cache; GalSim is imported only to make them the first time)
take ~1-2 s of CPU per process. Done at start, they overlap with the driver's
planning instead of delaying each worker's first task. In the server, when asked
(:data:`~mcalflow.pipeline.cluster.WORKER_SERVER_ENV`), the kernels of the run's first
input (or of a typical MEDS input) are loaded too
(:func:`~mcalflow.pipeline.warmup.warm_server_kernels`, ~0.35 s; compiled there when
numba's cache lacks them), so every forked worker starts with them.
"""

import atexit
import json
import os
import sys

from mcalflow.pipeline.cluster import WORKER_SERVER_ENV, worker_environ

# set only in the server's environment; its forked workers inherit the variable but not
# a fresh import of this module, and leave with os._exit anyway
SERVER = bool(os.environ.get(WORKER_SERVER_ENV))
if SERVER:  # before numpy loads: OpenBLAS and OpenMP read their thread counts as they do
    os.environ.update(worker_environ())

import distributed  # noqa: E402, F401 - the worker's own modules, for the forked workers

import mcalflow.measurement  # noqa: E402, F401 - the kernels' modules
from mcalflow.metacal.engine_fourier import load_tables  # noqa: E402
from mcalflow.pipeline import graph  # noqa: E402, F401 - imported for its side effect

load_tables()


def _leave() -> None:
    """The server's last exit handler: leave without the interpreter's teardown (~0.5 s
    with these modules), during which it would still hold the driver's stdout and
    stderr (a caller reading them to the end waits for it); it has nothing to write."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if SERVER:
    role = os.environ[WORKER_SERVER_ENV]
    if role != "cold":
        from mcalflow.pipeline.warmup import warm_server_kernels

        warm_server_kernels(None if role == "warm" else json.loads(role))
    atexit.register(_leave)
