"""Where the graph runs: a LocalCluster on loopback by default, or an existing scheduler.

Dask's comms and dashboard have no authentication, so nothing here listens beyond
127.0.0.1 unless asked: the LocalCluster's scheduler, dashboard, workers and nannies are
all on loopback, ``--dashboard-address`` opens the dashboard elsewhere (with a warning),
and a remote scheduler is reached over TLS (``tls://``, certificates from ``--tls-*`` or
from Dask's ``distributed.comm.tls`` configuration).

``dask`` and ``distributed`` are imported inside the functions that use them: the CLI
builds its parser (:func:`add_cluster_arguments`) for every sub-command, and importing
distributed costs ~0.6 s.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import logging
import os
import re
import sys
import threading
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from mcalflow.errors import ClusterConfigError, SchedulerUnreachableError

if TYPE_CHECKING:
    from distributed import Client, Security

    from mcalflow.pipeline.jobqueue import JobQueueConfig

#: glibc malloc settings for worker processes. Dask's nanny starts workers with
#: MALLOC_TRIM_THRESHOLD_=65536, so every freed temporary above 64 KiB goes back to the
#: OS and the next batch page-faults it in again: measured 0.3-0.5 ms of system time per
#: object (run_part 1.9 ms in a worker vs 1.3 in-process). Keeping up to 256 MiB of freed
#: heap and serving allocations below 32 MiB (glibc's maximum) from it closes the gap
#: (1.30 vs 1.22 ms) for a few hundred MiB more resident memory per worker.
WORKER_MALLOC_ENV = {"MALLOC_TRIM_THRESHOLD_": 2**28, "MALLOC_MMAP_THRESHOLD_": 2**25}

#: imported by every LocalCluster worker as it starts (Dask's ``preload``), so the ~1 s
#: of imports happens while the driver plans, not in each worker's first task
WORKER_PRELOAD = "mcalflow.pipeline.preload"

#: Dask's housekeeping, slowed for long single-threaded tasks. Idle, a LocalCluster(2) with
#: Dask's defaults spends 19% of a core (scheduler and nannies 8.6%, the two workers 10.8%:
#: the statistical profiler samples every 10 ms, the event loop ticks every 20 ms, the
#: system monitor polls psutil twice a second, the nannies' memory monitor ten times);
#: with these, 2.2%. The cost is the dashboard's Profile page (empty) and coarser
#: system plots. A value the user's Dask configuration changes is kept
#: (:func:`housekeeping_config`).
HOUSEKEEPING = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}

#: how a LocalCluster's nannies start their workers: forked from one server process that
#: imported :data:`WORKER_PRELOAD` once (:func:`start_worker_server`), instead of each
#: worker starting a fresh interpreter and importing it (~1.3 s of CPU per worker, on the
#: cores where the driver imports and plans). A value in the user's Dask configuration
#: is kept, as for :data:`HOUSEKEEPING`.
WORKER_START = {"distributed.worker.multiprocessing-method": "forkserver"}

#: in the worker server's environment only, so that :mod:`mcalflow.pipeline.preload`
#: knows where it runs: "cold", "warm" (load the kernels of a MEDS input there too) or the
#: JSON of a run to load the kernels of (:func:`start_worker_server`)
WORKER_SERVER_ENV = "MCALFLOW_WORKER_SERVER"

#: this process's environment when it started the worker server (None: not started),
#: and what it was asked to warm (:func:`_server_role`)
_server_environ: dict[str, str] | None = None
_server_warm: str | None = None
#: mcalflow's source files when the server started (:func:`_code_stamp`)
_server_code: tuple | None = None
_server_lock = threading.Lock()

#: host of every LocalCluster listener (scheduler, workers, nannies, dashboard)
LOOPBACK_HOST = "127.0.0.1"
#: dashboard of the LocalCluster: loopback, a free port. Dask's usual ":0" binds every
#: interface, and anyone who reaches the dashboard sees the task graph, worker logs and
#: profiles without logging in.
DEFAULT_DASHBOARD = f"{LOOPBACK_HOST}:0"
#: seconds to wait for an existing scheduler to answer before giving up. Dask retries a
#: refused connection until its own timeout (30 s), so a mistyped address looked like a
#: hang. A running scheduler answers in milliseconds; 5 s still leaves room for a TLS
#: handshake with a scheduler busy registering thousands of workers at job start. Only
#: this first check uses it: the Client keeps Dask's timeouts, which also bound how long
#: it tries to reconnect after a network hiccup during a long run.
CONNECT_TIMEOUT = 5.0


def positive_int(text: str) -> int:
    """``argparse`` type: an integer >= 1 (a LocalCluster with 0 workers waits forever)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _split_host_port(address: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[IPv6]:PORT`` or ``:PORT`` as (host, port); ValueError otherwise."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(address)
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:  # an IPv6 address needs brackets, as in Dask
        raise ValueError(address)
    return host, int(port)


def host_port(text: str) -> str:
    """``argparse`` type for ``--dashboard-address``: ``HOST:PORT`` (port 0: any free one)."""
    try:
        _split_host_port(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected HOST:PORT (e.g. 127.0.0.1:8787, [::1]:8787), got {text!r}") from None
    return text


def dashboard_warning(address: str) -> str | None:
    """The warning for a dashboard reachable from other machines, or None on loopback.

    Parameters
    ----------
    address : str
        Dashboard address, ``HOST:PORT`` (an empty host, ``0.0.0.0`` or ``::`` is every
        interface, as in Dask).

    Returns
    -------
    str or None
    """
    host, _ = _split_host_port(address)
    if host == "localhost":
        return None
    try:
        ip = ipaddress.ip_address(host) if host else None
    except ValueError:  # a host name: it resolves to some interface of this machine
        ip = None
    if ip is not None and ip.is_loopback:
        return None
    where = "every interface" if not host or (ip is not None and ip.is_unspecified) else host
    return (f"mcalflow: warning: the dashboard at {address} answers on {where} "
            f"without authentication")


def add_cluster_arguments(parser: argparse.ArgumentParser, default_workers: int = 2,
                          workers_help: str | None = None) -> None:
    """Add ``--workers | --scheduler | --cluster``, ``--dashboard-address``, ``--tls-*``.

    :func:`cluster_options` turns the parsed values into :func:`dask_client` arguments.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    default_workers : int
        Default of ``--workers``.
    workers_help : str, optional
        Help of ``--workers`` (default: LocalCluster worker processes, one thread each).
    """
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_int, default=default_workers, metavar="N",
                       help=workers_help or f"LocalCluster worker processes, one thread each "
                                            f"(default {default_workers})")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="address of an existing scheduler: tcp://host:port, or "
                            "tls://host:port with certificates (--tls-* or Dask's config)")
    where.add_argument("--cluster", metavar="YAML", dest="cluster_file",
                       help="a SLURM or PBS cluster started for the run with dask-jobqueue "
                            "(kind: slurm|pbs and its keyword arguments, e.g. "
                            "deploy/slurm/cluster.yaml)")
    parser.add_argument("--dashboard-address", metavar="HOST:PORT", type=host_port,
                        help=f"where the LocalCluster dashboard listens (default "
                             f"{DEFAULT_DASHBOARD}: loopback, a free port; it has no "
                             f"authentication)")
    tls = parser.add_argument_group(
        "TLS to a tls:// scheduler", "without these, Dask's distributed.comm.tls.* config")
    tls.add_argument("--tls-ca-file", metavar="CA",
                     help="CA certificate (PEM) that signed the scheduler's certificate")
    tls.add_argument("--tls-cert", metavar="CERT", help="client certificate (PEM)")
    tls.add_argument("--tls-key", metavar="KEY",
                     help="client private key (PEM), unless it is in the --tls-cert file")


def cluster_options(args: argparse.Namespace) -> dict[str, Any]:
    """:func:`dask_client` keyword arguments from :func:`add_cluster_arguments` values.

    Parameters
    ----------
    args : argparse.Namespace
        With ``workers``, ``scheduler``, ``dashboard_address``, ``tls_ca_file``,
        ``tls_cert`` and ``tls_key``.

    Returns
    -------
    dict
        ``workers`` and ``dashboard_address`` for a LocalCluster, ``scheduler`` and
        ``security`` (None: Dask's configuration) for an existing scheduler, or
        ``jobqueue`` (the checked ``--cluster`` file) for a SLURM/PBS cluster.

    Raises
    ------
    ClusterConfigError
        TLS options without a ``tls://`` scheduler, ``--dashboard-address`` with one
        (its dashboard is set where it is started), or an invalid ``--cluster`` file.
    """
    tls = {"tls_ca_file": args.tls_ca_file, "tls_client_cert": args.tls_cert,
           "tls_client_key": args.tls_key}
    given = any(tls.values())
    if getattr(args, "cluster_file", None):
        if given or args.dashboard_address:
            raise ClusterConfigError("--tls-* and --dashboard-address do not apply to "
                                     "--cluster: set tls: and scheduler_options: in its file")
        from mcalflow.pipeline.jobqueue import load_cluster_config  # jobqueue imports this module

        return {"jobqueue": load_cluster_config(args.cluster_file)}
    if args.scheduler is None:
        if given:
            raise ClusterConfigError("--tls-ca-file, --tls-cert and --tls-key are for a "
                                     "tls:// --scheduler; the LocalCluster is on loopback")
        return {"workers": args.workers,
                "dashboard_address": args.dashboard_address or DEFAULT_DASHBOARD}
    if args.dashboard_address:
        raise ClusterConfigError("--dashboard-address is for the LocalCluster; an existing "
                                 "scheduler's dashboard is set where it is started "
                                 "(dask scheduler --dashboard-address)")
    security = None
    if given:
        if not args.scheduler.lower().startswith("tls://"):
            raise ClusterConfigError(f"--tls-* options need a tls:// scheduler address, "
                                     f"got {args.scheduler}")
        from distributed import Security

        # the command line is the whole TLS configuration: an option not given is not
        # filled in from Dask's config, so what runs is what was typed
        security = Security(require_encryption=True, **tls)
    return {"scheduler": args.scheduler, "security": security}


def _check_security(address: str, security: Security) -> None:
    """Certificates present and loadable for a ``tls://`` address (ClusterConfigError)."""
    from distributed.comm.addressing import parse_address

    try:
        scheme = parse_address(address)[0]
    except ValueError as err:
        raise ClusterConfigError(f"invalid scheduler address: {err}") from None
    if scheme != "tls":
        if security.require_encryption:
            raise ClusterConfigError(f"TLS is required (require_encryption) but the "
                                     f"scheduler address {address} is not tls://")
        return
    if not (security.tls_ca_file and security.tls_client_cert):
        raise ClusterConfigError(
            f"the scheduler {address} needs TLS certificates: give --tls-ca-file and "
            f"--tls-cert (and --tls-key unless the key is in the certificate file), or set "
            f"distributed.comm.tls.ca-file and distributed.comm.tls.client.cert in Dask's config")
    files = (("CA file", security.tls_ca_file), ("certificate", security.tls_client_cert),
             ("key", security.tls_client_key))
    for label, value in files:
        # a value with a newline is PEM text (Security.temporary()), not a path
        if value and "\n" not in value and not os.path.isfile(value):
            raise ClusterConfigError(f"TLS {label} not found: {value}")
    try:
        security.get_connection_args("client")  # loads them, as the Client will
    except (OSError, ValueError) as err:  # ssl.SSLError is an OSError
        paths = ", ".join(v for _, v in files if v and "\n" not in v) or "in memory"
        raise ClusterConfigError(f"cannot load the TLS certificates ({paths}): {err}") from None


def _one_line(err: BaseException) -> str:
    """An exception and its root cause (e.g. "Connection refused") as one line."""
    # Dask's comm errors start with the repr of the comm ("in <TLS (closed) local=...>: ")
    text = re.sub(r"^in <[^>]*>: ", "", str(err)) or type(err).__name__
    root, seen = err, {id(err)}
    while (nxt := root.__cause__) is not None and id(nxt) not in seen:
        root = nxt
        seen.add(id(nxt))
    cause = str(root) or type(root).__name__
    if root is not err and cause not in text:
        text += f": {cause}"
    return " ".join(text.split())


def _probe_scheduler(address: str, security: Security, timeout: float) -> None:
    """Connect to a scheduler and ask its identity, or raise SchedulerUnreachableError.

    The round trip matters with TLS 1.3, where a server that rejects the client's
    certificate says so only after the handshake. ``timeout`` (seconds) bounds the
    connection and the reply.
    """
    # with distributed's (see the module docstring): only a remote scheduler is probed,
    # and asyncio alone is ~0.1 s of every command's start
    import asyncio
    import ssl
    from concurrent.futures import ThreadPoolExecutor

    from distributed.comm import connect
    from distributed.comm.core import FatalCommClosedError
    from distributed.core import send_recv

    async def attempt() -> None:
        comm = await connect(address, timeout=timeout, **security.get_connection_args("client"))
        try:
            await asyncio.wait_for(send_recv(comm, op="identity"), timeout)
        finally:
            await comm.close()

    try:
        # a thread of its own: the caller may already run an event loop (a notebook)
        with ThreadPoolExecutor(1) as pool:
            pool.submit(asyncio.run, attempt()).result()
    except ValueError as err:  # a malformed address or unknown scheme
        raise ClusterConfigError(f"invalid scheduler address {address}: {err}") from None
    except OSError as err:  # refused, timed out, TLS rejected (TimeoutError is an OSError)
        reason = _one_line(err)
        chain, seen = err, set()
        while chain is not None and id(chain) not in seen:
            # Dask re-raises a certificate refused by the peer (unknown CA) as a
            # FatalCommClosedError without the SSLError attached
            if isinstance(chain, ssl.SSLError | FatalCommClosedError):
                reason += ("; the TLS handshake failed: check the CA file and the client "
                           "certificate against the scheduler's")
                break
            seen.add(id(chain))
            chain = chain.__cause__ or chain.__context__
        raise SchedulerUnreachableError(address, reason) from None


@contextlib.contextmanager
def dask_client(
    workers: int = 2,
    scheduler: str | None = None,
    dashboard_address: str = DEFAULT_DASHBOARD,
    quiet: bool = False,
    security: Security | None = None,
    connect_timeout: float = CONNECT_TIMEOUT,
    jobqueue: JobQueueConfig | None = None,
) -> Iterator[Client]:
    """A distributed Client, printing the dashboard URL.

    Parameters
    ----------
    workers : int
        Worker processes (one thread each) of the LocalCluster; ignored with
        ``scheduler``. One thread per process because the kernels are single-threaded
        numba/FFT code and GalSim is not thread-safe for our use. The workers get
        :data:`WORKER_MALLOC_ENV` (workers of an external scheduler are configured where
        they are started, see ``deploy/slurm``). Every listener of the LocalCluster is on
        :data:`LOOPBACK_HOST`.
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:port`` or ``tls://host:port``).
    dashboard_address : str
        Dashboard of the LocalCluster, ``HOST:PORT`` (port 0 picks a free one); a host
        other than loopback prints a warning to stderr. Ignored with ``scheduler``. Its
        Bokeh pages load on the first page viewed
        (:mod:`mcalflow.pipeline.dask_dashboard`).
    quiet : bool
        Do not print the dashboard line.
    security : distributed.Security, optional
        TLS settings for ``scheduler``; default ``Security()``, which reads
        ``distributed.comm.tls.*`` from Dask's configuration.
    connect_timeout : float
        Seconds for ``scheduler`` to answer (:data:`CONNECT_TIMEOUT`).
    jobqueue : JobQueueConfig, optional
        Start a SLURM/PBS cluster of this ``--cluster`` file instead
        (:func:`mcalflow.pipeline.jobqueue.start_cluster`); its jobs are cancelled on exit.

    Yields
    ------
    distributed.Client

    Raises
    ------
    ClusterConfigError
        ``workers`` < 1, a ``tls://`` scheduler without usable certificates, or an
        invalid address; raised before anything starts.
    SchedulerUnreachableError
        Nothing answered at ``scheduler`` within ``connect_timeout`` (refused, no such
        host, or the TLS handshake was rejected).
    """
    import dask
    from distributed import Client, LocalCluster, Security

    from mcalflow.pipeline.dask_dashboard import load_on_first_view

    if jobqueue is not None:
        from mcalflow.pipeline.jobqueue import start_cluster  # jobqueue imports this module

        cluster = start_cluster(jobqueue)  # says what it submitted, even when quiet
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
    elif scheduler:
        security = Security() if security is None else security
        _check_security(scheduler, security)
        _probe_scheduler(scheduler, security, connect_timeout)
        client = Client(scheduler, security=security)
        cluster = None
    else:
        if workers < 1:
            raise ClusterConfigError(f"a LocalCluster needs at least one worker, got {workers}")
        try:
            warning = dashboard_warning(dashboard_address)
        except ValueError:
            raise ClusterConfigError(f"invalid dashboard address {dashboard_address!r}, "
                                     f"expected HOST:PORT") from None
        if warning:
            print(warning, file=sys.stderr, flush=True)
        logging.getLogger("distributed").setLevel(logging.WARNING)
        environ = worker_environ()
        # forked workers get the server's environment, which has these; a cluster
        # started after the environment changed spawns its workers, so they see it
        start = WORKER_START if workers_fork() else {}
        with dask.config.set({**housekeeping_config(), **start,
                              "distributed.nanny.pre-spawn-environ": environ}):
            # host= puts the scheduler, nannies and workers (and their HTTP servers) on
            # loopback; the dashboard has its own address
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   host=LOOPBACK_HOST, dashboard_address=dashboard_address,
                                   preload=[WORKER_PRELOAD],
                                   scheduler_kwargs={"dashboard": False})
        load_on_first_view(cluster.scheduler)  # Bokeh's 0.85 s only for a page viewed
        client = Client(cluster)
    try:
        if not quiet:
            announce(client)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def user_unset(entries: dict[str, Any]) -> dict[str, Any]:
    """The ``entries`` (dotted Dask configuration keys) that the user's configuration
    leaves alone.

    A key set in a Dask YAML file or a ``DASK_*`` variable (even to distributed's
    default), or changed with ``dask.config.set``, keeps the user's value.

    Parameters
    ----------
    entries : dict
        Dotted keys and the values mcalflow would set.

    Returns
    -------
    dict
        Dotted keys and values for ``dask.config.set``.
    """
    import dask
    import distributed  # noqa: F401 - registers distributed's defaults

    defaults = dask.config.merge(*dask.config.defaults)
    files_and_env = dask.config.collect()  # the YAML files and DASK_* variables only
    missing = object()
    return {key: value for key, value in entries.items()
            if dask.config.get(key, missing, config=files_and_env) is missing
            and dask.config.get(key, None) == dask.config.get(key, None, config=defaults)}


def housekeeping_config() -> dict[str, Any]:
    """The entries of :data:`HOUSEKEEPING` that the user's Dask configuration leaves
    alone (:func:`user_unset`)."""
    return user_unset(HOUSEKEEPING)


def start_worker_server(warm: bool | dict = False) -> bool:
    """Start the process that LocalCluster workers fork from, importing their modules.

    Multiprocessing's ``forkserver``: a fresh interpreter that imports
    :data:`WORKER_PRELOAD` (distributed, the graph's modules, the engine's tables) once; each
    worker is then a fork of it, ready in milliseconds. Called as a command starts, the
    server imports on one core while the driver imports on the other. Its environment
    is this process's at the first call plus :func:`worker_environ`, and every
    worker forked from it inherits that environment (the working directory and
    ``sys.path`` follow this process at each start).

    Parameters
    ----------
    warm : bool or dict
        Also load kernels in the server (compiled there if numba's cache lacks them),
        so the workers start with them: True, those a MEDS input measures with
        (:func:`~mcalflow.pipeline.warmup.warm_typical_kernels`); a dict, those of a run
        (``inputs``, ``paired``, ``config`` file and ``overrides`` as ``mcalflow run``
        got them: :func:`~mcalflow.pipeline.warmup.warm_server_kernels`). Only the
        first call starts the server.

    Returns
    -------
    bool
        True when the server runs with the present environment, so workers may fork
        from it, and (with ``warm``) was started with this ``warm``; False when the
        environment changed since it started (workers then spawn, and see the change),
        when a source file of mcalflow changed since (spawned workers import it anew),
        or where there is no forkserver (Windows).
    """
    import multiprocessing
    from multiprocessing import forkserver

    global _server_environ, _server_warm, _server_code
    if "forkserver" not in multiprocessing.get_all_start_methods():  # Windows: spawn
        return False
    with _server_lock:
        if _server_environ is None:
            # what must be there as the interpreter starts; the thread counts are set by
            # the server itself, before numpy loads (reading Dask's configuration here
            # means importing dask, 0.2 s that the server's start would wait for)
            ours = {**{key: os.environ.get(key, str(value))
                       for key, value in WORKER_MALLOC_ENV.items()},
                    "PYTHONHASHSEED": HASH_SEED, WORKER_SERVER_ENV: _server_role(warm)}
            saved = {key: os.environ.get(key) for key in ours}
            environ = dict(os.environ)
            os.environ.update(ours)  # the server is spawned with os.environ
            try:
                multiprocessing.get_context("forkserver").set_forkserver_preload(
                    [WORKER_PRELOAD])
                _server_code = _code_stamp()
                forkserver.ensure_running()
                _server_environ, _server_warm = environ, ours[WORKER_SERVER_ENV]
            finally:
                for key, value in saved.items():
                    if value is None:
                        os.environ.pop(key, None)
                    else:
                        os.environ[key] = value
        if warm and _server_role(warm) != _server_warm:
            return False
        if _code_stamp() != _server_code:  # mcalflow edited or reinstalled since
            return False
        if _server_environ == dict(os.environ):  # the usual case: no need to read Dask's config
            return True
        return _user_environ(_server_environ) == _user_environ(os.environ)


def _code_stamp() -> tuple:
    """Path, size and modification time of every source file of the mcalflow package.

    The server keeps the modules it imported at its start; once a file changes (an
    edited or reinstalled mcalflow, e.g. in a notebook), its forks would measure with
    the old code, so workers spawn instead and import the new one. ~1 ms.
    """
    import mcalflow

    root = os.path.dirname(os.path.abspath(mcalflow.__file__))
    out = []
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(files):
            if name.endswith(".py"):
                st = os.stat(os.path.join(folder, name))
                out.append((os.path.join(folder, name), st.st_size, st.st_mtime_ns))
    return tuple(out)


def _server_role(warm: bool | dict) -> str:
    if isinstance(warm, dict):
        return json.dumps(warm)
    return "warm" if warm else "cold"


def workers_fork() -> bool:
    """Whether a LocalCluster started now forks its workers from the worker server
    (starting it, without warming, if it is not running): unless the user's Dask
    configuration sets ``distributed.worker.multiprocessing-method``, or this process's
    environment changed since the server started (:func:`start_worker_server`).

    Not while another thread starts a LocalCluster: that sets Dask's (global) start
    method meanwhile, which this would read as the user's."""
    return bool(user_unset(WORKER_START)) and start_worker_server()


#: the hash seed Dask's nanny gives every worker it spawns unless its configuration
#: says otherwise (distributed PR 8400): the same string hashes, so the same set and
#: dict orders, in every worker and every run. Forked workers have it from the server.
HASH_SEED = "6640"


def worker_environ() -> dict[str, str]:
    """What Dask's nanny gives the LocalCluster's workers on top of this process's
    environment: ``distributed.nanny.pre-spawn-environ`` (one thread for OpenMP, MKL
    and OpenBLAS, unless this process's environment says otherwise) with
    :data:`WORKER_MALLOC_ENV`, and ``PYTHONHASHSEED``, as strings.

    Read without importing distributed (~0.5 s): its defaults come from its YAML file,
    as it loads them itself.
    """
    import importlib.util

    import dask.config
    import yaml

    key = "distributed.nanny.pre-spawn-environ"
    defaults: dict = {}
    spec = importlib.util.find_spec("distributed")
    if spec is not None and spec.origin:
        with open(os.path.join(os.path.dirname(spec.origin), "distributed.yaml")) as f:
            defaults = dask.config.get(key, {}, config=yaml.safe_load(f))
    config = {**defaults, **dask.config.get(key, {}), **WORKER_MALLOC_ENV}
    # as the nanny: a variable of this process wins over the configuration, None unsets
    environ = {name: os.environ.get(name, str(value)) for name, value in config.items()
               if value is not None}
    if environ.get("PYTHONHASHSEED", "0") == "0":
        environ["PYTHONHASHSEED"] = HASH_SEED
    return environ


def _user_environ(environ) -> dict[str, str]:
    """``environ`` without what the worker server and Dask's nanny add to it (a
    spawning nanny sets :func:`worker_environ`'s entries in this process's environment,
    for good)."""
    ours = set(worker_environ()) | {WORKER_SERVER_ENV, "__DASK_PARENT_PID"}  # Dask's proctitle
    return {key: value for key, value in environ.items() if key not in ours}


def housekeeping_environ() -> dict[str, str]:
    """:data:`HOUSEKEEPING` as ``DASK_*`` environment variables, for worker processes
    started by a batch system (they read Dask's configuration from the environment)."""
    return {"DASK_" + key.upper().replace(".", "__").replace("-", "_"): str(value)
            for key, value in HOUSEKEEPING.items()}


def announce(client: Client) -> None:
    """Print the workers and the dashboard address of ``client`` (one line)."""
    n = len(client.scheduler_info(n_workers=-1)["workers"])
    print(f"dask: {n} workers, dashboard {client.dashboard_link}", flush=True)


class StartingClient:
    """:func:`dask_client` started in a thread, so a LocalCluster's workers spawn (and
    import) while the driver does other work; :meth:`result` waits for it.

    A context manager: leaving it waits for the start, then closes the client and its
    cluster. Nothing is printed until :meth:`result`, so a run refused in the meantime
    shows only its error.

    Parameters
    ----------
    quiet : bool
        Do not print the dashboard line in :meth:`result`.
    **options
        :func:`dask_client` arguments (:func:`cluster_options`).
    """

    def __init__(self, quiet: bool = False, **options):
        # Dask's modules are imported here, in the caller's thread, before the start
        # thread: two threads importing them at once can meet one half-initialised
        import distributed  # noqa: F401

        self._quiet = quiet
        self._manager = dask_client(**options, quiet=True)
        self._client: Client | None = None
        self._error: BaseException | None = None
        self._closer: threading.Thread | None = None
        self._thread = threading.Thread(target=self._start, name="mcalflow-cluster-start",
                                         daemon=True)
        self._thread.start()

    def _start(self) -> None:
        try:
            self._client = self._manager.__enter__()
        except BaseException as err:  # re-raised in the caller's thread by result()
            self._error = err

    def result(self) -> Client:
        """The client, once started.

        Raises
        ------
        ClusterError
            As :func:`dask_client`.
        """
        self._thread.join()
        if self._error is not None:
            raise self._error
        if not self._quiet:
            announce(self._client)
            self._quiet = True
        return self._client

    def close_in_background(self) -> None:
        """Close the client, then start closing its cluster in a thread, for a caller
        whose remaining work needs no cluster (the run's outputs and figure overlap the
        workers' shutdown); leaving the context manager waits for it."""
        self._thread.join()
        if self._error is not None or self._closer is not None:
            return
        # the client closes here, in the caller's thread, and with it Dask's default-
        # scheduler setting: closed in the thread, it raced the caller's own use of Dask's
        # (global) configuration: xarray asks for the scheduler while writing sums.nc
        # ("Requested dask.distributed scheduler but no Client active"), and a restore
        # after another client's set left 'dask.distributed' with no client. Only the
        # cluster's shutdown, the slow part, overlaps (closing the client again is a no-op)
        self._client.close()
        self._closer = threading.Thread(target=self._manager.__exit__, args=(None, None, None),
                                        name="mcalflow-cluster-close", daemon=True)
        self._closer.start()

    def __enter__(self) -> StartingClient:
        return self

    def __exit__(self, *exc) -> bool:
        self._thread.join()
        if self._closer is not None:
            self._closer.join()
            return False
        if self._error is None:
            return bool(self._manager.__exit__(*exc))
        return False
