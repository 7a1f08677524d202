"""Serving the dashboard: a Bokeh server (through Panel), in the foreground or a thread.

Loopback by default, like the Dask dashboard of the LocalCluster
(:mod:`mcalflow.pipeline.cluster`): another address is served only when asked, with the
same warning (:func:`~mcalflow.pipeline.cluster.dashboard_warning`), since the page has
no authentication. Browsers are accepted from ``localhost``/``127.0.0.1`` and the bound
address at the served port; an SSH tunnel with another local port needs
``--allow-origin localhost:PORT`` (see docs/dashboard.md).
"""

from __future__ import annotations

import asyncio
import importlib.util
import socket
import sys
import threading
import time

from mcalflow.errors import DashboardError
from mcalflow.pipeline.cluster import dashboard_warning

#: what to install when Panel is missing
INSTALL_HINT = "pip install 'mcalflow[dashboard]' (or: pip install panel)"
TITLE = "mcalflow dashboard"


def require_panel() -> None:
    """Raise :class:`DashboardError` with the install hint when Panel is not installed."""
    if importlib.util.find_spec("panel") is None:
        raise DashboardError(f"the dashboard needs Panel, which is not installed: "
                             f"{INSTALL_HINT}")


def free_port(address: str = "127.0.0.1") -> int:
    """A port that is free on ``address`` now."""
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.bind((address, 0))
        return int(sock.getsockname()[1])


def origins(address: str, port: int, extra=()) -> list[str]:
    """Websocket origins a browser may load the page from."""
    hosts = ["localhost", "127.0.0.1"]
    if address and address not in hosts and address not in ("0.0.0.0", "::"):
        hosts.append(f"[{address}]" if ":" in address else address)
    return [f"{h}:{port}" for h in hosts] + list(extra)


def url(address: str, port: int) -> str:
    """The address to open in a browser."""
    host = address if address not in ("", "0.0.0.0", "::") else socket.gethostname()
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{port}/"


class DashboardServer:
    """The Bokeh server of one :class:`~mcalflow.dashboard.app.Dashboard`.

    Parameters
    ----------
    app : Dashboard
    address : str
        Interface to listen on (default loopback).
    port : int
        Port; 0 picks a free one.
    allow_origin : sequence of str
        More ``HOST:PORT`` origins to accept (an SSH tunnel's local side).

    Attributes
    ----------
    linger : float
        Seconds :meth:`stop` keeps serving first, so open pages get the last refresh.
    """

    def __init__(self, app, address: str = "127.0.0.1", port: int = 0, allow_origin=()):
        self.app = app
        self.address = address
        self.port = int(port) or free_port(address)
        self.allow_origin = list(allow_origin)
        self.warning = dashboard_warning(
            f"[{address}]:{self.port}" if ":" in address else f"{address}:{self.port}")
        self._server = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.linger = 0.0

    @property
    def url(self) -> str:
        return url(self.address, self.port)

    def _make(self, loop):
        # Panel (optional) and its server's loop (tornado) are imported where a page is
        # served: this module also answers require_panel() when Panel is missing
        from panel.io.server import get_server

        try:
            return get_server({"/": self.app.page}, port=self.port, address=self.address,
                              websocket_origin=origins(self.address, self.port,
                                                       self.allow_origin),
                              loop=loop, show=False, start=False, title=TITLE)
        except OSError as err:
            raise DashboardError(f"cannot serve the dashboard on {self.address}:{self.port}: "
                                 f"{err.strerror or err}") from None

    def _warn(self) -> None:
        if self.warning:
            print(self.warning, file=sys.stderr, flush=True)

    def serve_forever(self) -> None:
        """Serve in this thread until interrupted (Ctrl-C)."""
        from tornado.ioloop import IOLoop  # where a page is served (see _make)

        self._warn()
        server = self._make(IOLoop.current())
        print(f"mcalflow dashboard: {self.url} (Ctrl-C to stop)", flush=True)
        server.start()
        try:
            server.io_loop.start()
        except KeyboardInterrupt:
            pass
        finally:
            server.stop()
            self.app.close()

    def start(self, timeout: float = 30.0) -> str:
        """Serve from a background (daemon) thread; returns the URL once it listens.

        Raises
        ------
        DashboardError
            When the server cannot start (e.g. the port is taken).
        """
        self._warn()
        self._thread = threading.Thread(target=self._run, name="mcalflow-dashboard",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise DashboardError(f"the dashboard did not start within {timeout:.0f} s")
        if self._error is not None:
            raise self._error
        return self.url

    def _run(self) -> None:
        from tornado.ioloop import IOLoop  # where a page is served (see _make)

        loop = IOLoop(make_current=False)
        asyncio.set_event_loop(loop.asyncio_loop)
        try:
            self._server = self._make(loop)
            self._server.start()
        except BaseException as err:  # noqa: BLE001 - handed to start()
            self._error = err if isinstance(err, DashboardError) else DashboardError(
                f"cannot start the dashboard: {err}")
            self._ready.set()
            return
        self._ready.set()
        loop.start()
        loop.close(all_fds=True)

    def stop(self) -> None:
        """Stop a background server and what the dashboard started."""
        server = self._server
        if server is not None and self._thread is not None:
            time.sleep(self.linger)
            loop = server.io_loop

            def shutdown() -> None:
                server.stop()
                loop.stop()

            loop.add_callback(shutdown)
            self._thread.join(timeout=10)
        self.app.close()
