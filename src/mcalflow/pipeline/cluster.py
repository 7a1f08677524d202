"""Where the graph runs: a LocalCluster by default, or an existing scheduler."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

import dask
from distributed import Client, LocalCluster

#: glibc malloc settings for worker processes. Dask's nanny starts workers with
#: MALLOC_TRIM_THRESHOLD_=65536, so every freed temporary above 64 KiB goes back to the
#: OS and the next batch page-faults it in again: measured 0.3-0.5 ms of system time per
#: object (run_part 1.9 ms in a worker vs 1.3 in-process). Keeping up to 256 MiB of freed
#: heap and serving allocations below 32 MiB (glibc's maximum) from it closes the gap
#: (1.30 vs 1.22 ms) for a few hundred MiB more resident memory per worker.
WORKER_MALLOC_ENV = {"MALLOC_TRIM_THRESHOLD_": 2**28, "MALLOC_MMAP_THRESHOLD_": 2**25}


@contextlib.contextmanager
def dask_client(
    workers: int = 2, scheduler: str | None = None, dashboard: str = ":0", quiet: bool = False
) -> Iterator[Client]:
    """A distributed Client, printing the dashboard URL.

    Parameters
    ----------
    workers : int
        Worker processes (one thread each) of the LocalCluster; ignored with
        ``scheduler``. One thread per process because the kernels are single-threaded
        numba/FFT code and GalSim is not thread-safe for our use. The workers get
        :data:`WORKER_MALLOC_ENV` (workers of an external scheduler are configured where
        they are started, see ``deploy/slurm``).
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:port``).
    dashboard : str
        Dashboard address of the LocalCluster (``":0"`` picks a free port).
    quiet : bool
        Do not print the dashboard line.

    Yields
    ------
    distributed.Client
    """
    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        logging.getLogger("distributed").setLevel(logging.WARNING)
        environ = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}),
                   **WORKER_MALLOC_ENV}
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=dashboard)
        client = Client(cluster)
    try:
        if not quiet:
            n = len(client.scheduler_info(n_workers=-1)["workers"])
            print(f"dask: {n} workers, dashboard {client.dashboard_link}", flush=True)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
