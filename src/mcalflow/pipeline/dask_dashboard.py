"""Dask's dashboard of a LocalCluster, loaded on its first page view.

Dask's scheduler imports Bokeh and builds its dashboard as it starts: ~0.85 s of the
driver's CPU (measured after ``import distributed``), in the seconds when the driver
imports and plans on one core while the workers' server loads on the other, for a
page most runs never show. A LocalCluster of :func:`~mcalflow.pipeline.cluster.dask_client`
starts its scheduler with the HTTP server (same address, same URL printed, Dask's
``/health``, ``/metrics``, ``/info`` and ``/json`` routes) and without the Bokeh
pages; :func:`load_on_first_view` gives that server a last route, tried after all of
Dask's: a request for any page it does not know loads the dashboard (Bokeh imported in
a thread, then Dask's own ``distributed.dashboard.scheduler.connect`` on the scheduler's
event loop, as the scheduler would have done) and is redirected to the same address,
now served by it. The first page takes about a second longer; nothing else changes.
"""

from __future__ import annotations

import asyncio
import importlib
from typing import TYPE_CHECKING

from tornado import web

if TYPE_CHECKING:
    from distributed import Scheduler

#: the module whose ``connect`` adds Dask's Bokeh pages to a scheduler's HTTP server
DASHBOARD_MODULE = "distributed.dashboard.scheduler"


class _Loader:
    """Loads the dashboard once, however many requests wait for it."""

    def __init__(self, scheduler: Scheduler, prefix: str) -> None:
        self.scheduler = scheduler
        self.prefix = prefix
        self.application: web.Application | None = None  # the route that waits for us
        self.error: str | None = None
        self._task: asyncio.Task | None = None

    async def load(self) -> None:
        if self._task is None:
            self._task = asyncio.ensure_future(self._load())
        await asyncio.shield(self._task)

    async def _load(self) -> None:
        loop = asyncio.get_running_loop()
        try:  # the import (Bokeh) in a thread: the scheduler's loop keeps serving meanwhile
            module = await loop.run_in_executor(None, importlib.import_module,
                                                DASHBOARD_MODULE)
        except ImportError as err:
            self.error = f"Dask's dashboard is not available: {err}"
            return
        http = self.scheduler.http_application
        module.connect(http, self.scheduler.http_server, self.scheduler, prefix=self.prefix)
        # from now on Dask's pages answer; a request for an unknown page is Dask's 404
        http.applications.remove(self.application)


class _LoadThenRedirect(web.RequestHandler):
    def initialize(self, loader: _Loader) -> None:
        self.loader = loader

    async def get(self, *args) -> None:
        await self.loader.load()
        if self.loader.error is not None:
            self.set_status(503)
            self.finish(self.loader.error)
            return
        self.redirect(self.request.uri)


def load_on_first_view(scheduler: Scheduler, prefix: str = "/") -> None:
    """Make ``scheduler``'s HTTP server load Dask's dashboard on its first page request.

    For a scheduler started with ``dashboard=False`` and a dashboard address (its HTTP
    server then runs, without the Bokeh pages). From any thread: it only adds a route.

    Parameters
    ----------
    scheduler : distributed.Scheduler
        A scheduler of this process (a LocalCluster's).
    prefix : str
        The scheduler's ``http_prefix`` (Dask's default ``/``).
    """
    loader = _Loader(scheduler, prefix)
    loader.application = web.Application([(r"/.*", _LoadThenRedirect, {"loader": loader})])
    scheduler.http_application.add_application(loader.application)
