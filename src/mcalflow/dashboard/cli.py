"""`mcalflow dashboard DIR`, and the dashboard of `mcalflow run ... --dashboard`.

Building the ``mcalflow`` parser imports this module for every sub-command, and Panel
is optional (``mcalflow[dashboard]``), so the dashboard's own modules (Panel, Bokeh,
the sums) are imported when a page is served, after
:func:`~mcalflow.dashboard.server.require_panel`.
"""

from __future__ import annotations

import argparse
import os
import sys

from mcalflow.errors import USER_ERRORS, InputNotFoundError, McalflowValueError
from mcalflow.pipeline.cluster import add_cluster_arguments, cluster_options

#: port of `mcalflow dashboard` (Bokeh's usual one); `run --dashboard` picks a free one
DEFAULT_PORT = 5006


def register(sub) -> None:
    """Add the ``dashboard`` sub-command."""
    p = sub.add_parser("dashboard", help="serve the calibration dashboard of a run directory",
                       description="Serve a page with a run's progress, shear per cut, m and "
                                   "c, histograms, flag counts and jackknife patches, from "
                                   "its sums; cuts typed on the page are computed over the "
                                   "catalog parts on Dask (--workers | --scheduler).")
    p.add_argument("out", help="run directory (finished, or being written by mcalflow run)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"port of the page (default {DEFAULT_PORT}; 0: a free one)")
    p.add_argument("--address", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1: this machine only; the "
                        "page has no authentication, reach it through an SSH tunnel)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="HOST:PORT",
                   help="also accept pages loaded from HOST:PORT (e.g. localhost:8888 for "
                        "an SSH tunnel with another local port; repeatable)")
    add_cluster_arguments(p)  # where cuts added on the page are computed
    p.set_defaults(func=_dashboard)


def _dashboard(args: argparse.Namespace) -> int:
    from mcalflow.dashboard.server import require_panel

    try:
        if not os.path.isdir(args.out):
            raise InputNotFoundError(f"run directory {args.out} not found")
        if not 0 <= args.port <= 65535:
            raise McalflowValueError(f"--port must be in 0-65535 (got {args.port})")
        require_panel()
        options = cluster_options(args)
        from mcalflow.dashboard.app import Dashboard
        from mcalflow.dashboard.cuts import ClientProvider
        from mcalflow.dashboard.server import DashboardServer

        app = Dashboard(args.out, ClientProvider(options=options))
        server = DashboardServer(app, args.address, args.port, args.allow_origin)
        server.serve_forever()
    except USER_ERRORS as err:
        print(f"mcalflow dashboard: error: {err}", file=sys.stderr)
        return 2
    return 0


def serve_run(out: str, client, port: int = 0):
    """Serve the dashboard of a run from its driver, in a background thread.

    Cuts added on the page use the run's ``client``. The URL is printed beside the Dask
    dashboard's; the page stops with the run.

    Parameters
    ----------
    out : str
        Run directory.
    client : distributed.Client
    port : int
        Port on 127.0.0.1 (0: a free one).

    Returns
    -------
    DashboardServer
        Call ``stop()`` when the run ends.
    """
    from mcalflow.dashboard.app import Dashboard
    from mcalflow.dashboard.cuts import ClientProvider
    from mcalflow.dashboard.server import DashboardServer

    app = Dashboard(out, ClientProvider(client))
    server = DashboardServer(app, "127.0.0.1", port)
    server.linger = 2.0 * app.refresh_ms / 1000  # open pages see the run finish
    link = server.start()
    print(f"mcalflow: calibration dashboard {link} (stops with the run; afterwards: "
          f"mcalflow dashboard {out})", flush=True)
    return server
