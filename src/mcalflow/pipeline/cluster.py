"""Where the graph runs: a LocalCluster by default, or an existing scheduler."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

from distributed import Client, LocalCluster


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
        numba/FFT code and GalSim is not thread-safe for our use.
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
