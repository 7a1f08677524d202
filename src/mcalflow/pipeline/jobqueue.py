"""HPC batch systems through dask-jobqueue: ``mcalflow run ... --cluster cluster.yaml``.

The YAML file is a mapping of the keyword arguments of ``dask_jobqueue.SLURMCluster``
or ``dask_jobqueue.PBSCluster`` (``cores``, ``memory``, ``walltime``, ``queue``,
``account``, ``job_extra_directives``, ``job_script_prologue``, ``local_directory``,
``interface``, ...; ``-`` and ``_`` are the same in names, as in Dask's own config),
plus a few keys of mcalflow's own::

    kind: slurm            # required: slurm | pbs
    jobs: 4                # batch jobs to submit (default 1), or
    # workers: 128         # worker processes (jobs = ceil(workers / processes)), or
    # adapt: {minimum_jobs: 0, maximum_jobs: 16}   # let Dask ask for jobs as needed
    tls: true              # default: certificates made for this cluster (see below)
    cores: 32              # the rest: SLURMCluster / PBSCluster keyword arguments
    memory: 64GB
    walltime: "04:00:00"

``mcalflow run`` starts the cluster (its scheduler runs in the ``mcalflow run``
process, which must be reachable from the compute nodes: a login node or a job of its
own), submits the jobs, runs, and cancels the jobs when it ends. What mcalflow adds to
the keyword arguments, unless the file sets it:

- ``processes = cores``: one single-threaded worker per core (the kernels are
  single-threaded numba/FFT code and GalSim is not used from threads); a file asking
  for more than one thread per worker is refused.
- the worker malloc settings of :data:`mcalflow.pipeline.cluster.WORKER_MALLOC_ENV`
  (and one BLAS/OpenMP thread), exported at the top of every job script as Dask's
  ``distributed.nanny.pre-spawn-environ`` (an exported ``MALLOC_TRIM_THRESHOLD_`` alone
  would be overridden by the nanny's own setting), and Dask's slowed housekeeping
  (:data:`mcalflow.pipeline.cluster.HOUSEKEEPING`: no statistical profiler, a 1 s event
  loop tick) as ``DASK_*`` variables, unless the job's environment sets them.
- TLS (``tls: true``): ``distributed.Security.temporary()`` makes a CA and a
  certificate in memory for this cluster only (the CA key never touches a disk); the
  workers' copies are written, mode 0600, to ``shared_temp_directory`` (default
  :data:`DEFAULT_SHARED_TEMP`, created mode 0700: it must be on a file system the
  compute nodes see) and removed when the cluster closes. ``tls: {ca_file: ..., cert:
  ..., key: ...}`` uses your own files; ``tls: false`` is plain ``tcp://`` (a private
  network only, with a warning).
- the scheduler's dashboard on loopback with a free port (``scheduler_options:
  {dashboard_address: HOST:PORT}`` to choose, with a warning off loopback) and the
  workers' HTTP servers on their own loopback (``--dashboard-address 127.0.0.1:0``).

Errors in the file (unknown kind, unknown or misspelt option, a value the cluster
class refuses, missing ``sbatch``/``qsub``) are :class:`ClusterConfigError` with a
one-line message, before any job is submitted.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import math
import os
import shutil
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import yaml

from mcalflow.pipeline.cluster import (
    DEFAULT_DASHBOARD,
    LOOPBACK_HOST,
    WORKER_MALLOC_ENV,
    ClusterConfigError,
    dashboard_warning,
    housekeeping_environ,
)

if TYPE_CHECKING:
    from dask_jobqueue import JobQueueCluster
    from distributed import Security

#: batch system name -> dask_jobqueue cluster class
KINDS = {"slurm": "SLURMCluster", "pbs": "PBSCluster"}
#: keys of the YAML file that are mcalflow's, not keyword arguments of the cluster class
OWN_KEYS = ("kind", "jobs", "workers", "adapt", "tls")
#: where the workers' copies of temporary TLS certificates go when the file does not say:
#: the home directory is on the shared file system at nearly every HPC site
DEFAULT_SHARED_TEMP = "~/.cache/mcalflow/jobqueue"
#: environment of every worker process besides :data:`WORKER_MALLOC_ENV`: one BLAS /
#: OpenMP thread, as the workers are single-threaded (as in deploy/slurm's script)
WORKER_THREAD_ENV = {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}
#: cluster arguments given another way in the file: name -> what to write instead
MOVED = {
    "n_workers": "jobs: N or workers: N",
    "dashboard_address": "scheduler_options: {dashboard_address: HOST:PORT}",
    "host": "scheduler_options: {host: HOST} (or interface:)",
    "security": "tls: (true, false or {ca_file:, cert:, key:})",
    "protocol": "tls: (true, false or {ca_file:, cert:, key:})",
}
#: arguments of adapt() accepted under ``adapt:``
ADAPT_KEYS = ("minimum", "maximum", "minimum_jobs", "maximum_jobs", "minimum_memory",
              "maximum_memory", "interval", "wait_count", "target_duration")


@dataclass(frozen=True)
class JobQueueConfig:
    """A validated ``--cluster`` file: which cluster class, its arguments, how to scale.

    Attributes
    ----------
    path : str
        The YAML file (for messages).
    kind : str
        ``"slurm"`` or ``"pbs"``.
    kwargs : dict
        Keyword arguments of the cluster class, mcalflow's defaults included, except
        ``security`` (see :attr:`tls`).
    jobs : int or None
        Batch jobs to submit (``cluster.scale(jobs=...)``).
    workers : int or None
        Worker processes to ask for instead (``cluster.scale(n=...)``).
    adapt : dict or None
        Arguments of ``cluster.adapt`` instead of a fixed size.
    tls : bool or dict
        True: temporary certificates; False: no TLS; a dict with ``ca_file``, ``cert``
        and optionally ``key``: those files.
    """

    path: str
    kind: str
    kwargs: dict[str, Any]
    jobs: int | None = 1
    workers: int | None = None
    adapt: dict[str, Any] | None = None
    tls: bool | dict[str, str] = True
    warnings: tuple[str, ...] = field(default=(), compare=False)

    @property
    def cluster_class(self) -> type[JobQueueCluster]:
        """The dask_jobqueue class (``SLURMCluster`` or ``PBSCluster``)."""
        return _cluster_class(self.kind, self.path)

    @property
    def processes(self) -> int:
        """Worker processes per job."""
        return int(self.kwargs["processes"])

    def describe_scale(self) -> str:
        """How the cluster is sized, for the start message."""
        if self.adapt is not None:
            return "adaptive (" + ", ".join(f"{k}={v}" for k, v in self.adapt.items()) + ")"
        jobs = self.jobs if self.workers is None else math.ceil(self.workers / self.processes)
        return f"{jobs} {self.kind} jobs of {self.processes} workers"


def _cluster_class(kind: str, path: str) -> type[JobQueueCluster]:
    try:
        module = importlib.import_module("dask_jobqueue")
    except ImportError:
        raise ClusterConfigError(f"{path}: --cluster needs dask-jobqueue: pip install "
                                 f"'mcalflow[hpc]'") from None
    return getattr(module, KINDS[kind])


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _allowed_arguments(cls: type) -> set[str]:
    """Keyword arguments of a dask_jobqueue cluster class and of its job class."""
    names: set[str] = set()
    for klass in (*cls.__mro__, *cls.job_cls.__mro__):
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        for p in inspect.signature(init).parameters.values():
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name != "self":
                names.add(p.name)
    # set by the cluster itself, or by mcalflow from `tls:`
    return names - {"scheduler", "name", "job_cls", "loop", "asynchronous", "security",
                    "scheduler_cls", *MOVED}


def _positive_int(path: str, key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ClusterConfigError(f"{path}: {key} must be a positive integer, got {value!r}")
    return value


def _read_yaml(path: str) -> dict[str, Any]:
    try:
        with open(path) as fh:
            data = yaml.safe_load(fh)
    except OSError as err:
        raise ClusterConfigError(f"cannot read the cluster file {path}: "
                                 f"{err.strerror or err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or err
        raise ClusterConfigError(f"{path}: not valid YAML{where}: {_one_line(problem)}") from None
    if not isinstance(data, Mapping):
        raise ClusterConfigError(f"{path}: expected a mapping of cluster options "
                                 f"(kind: slurm|pbs, cores:, memory:, ...), got "
                                 f"{type(data).__name__}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        if not isinstance(key, str):
            raise ClusterConfigError(f"{path}: option names must be strings, got {key!r}")
        name = key.replace("-", "_")
        if name in out:
            raise ClusterConfigError(f"{path}: {key!r} is given twice")
        out[name] = value
    return out


def _check_tls(path: str, tls: Any) -> bool | dict[str, str]:
    if isinstance(tls, bool):
        return tls
    if not isinstance(tls, Mapping):
        raise ClusterConfigError(f"{path}: tls must be true, false or a mapping with "
                                 f"ca_file, cert and key, got {tls!r}")
    tls = {str(k).replace("-", "_"): v for k, v in tls.items()}
    unknown = set(tls) - {"ca_file", "cert", "key"}
    if unknown or not tls.get("ca_file") or not tls.get("cert"):
        extra = f"; unknown: {', '.join(sorted(unknown))}" if unknown else ""
        raise ClusterConfigError(f"{path}: tls needs ca_file and cert (and key unless it is "
                                 f"in the cert file){extra}")
    for label, value in tls.items():
        expanded = os.path.expanduser(os.path.expandvars(str(value)))
        if not os.path.isfile(expanded):
            raise ClusterConfigError(f"{path}: TLS {label} not found: {value}")
        tls[label] = expanded
    return tls


def _threads(path: str, kwargs: dict[str, Any]) -> None:
    """Fill ``processes`` and refuse more than one thread per worker process."""
    cores = kwargs.get("cores")
    if cores is None:
        raise ClusterConfigError(f"{path}: cores (cores per job) is required")
    _positive_int(path, "cores", cores)
    processes = kwargs.setdefault("processes", cores)
    _positive_int(path, "processes", processes)
    if cores != processes:
        raise ClusterConfigError(
            f"{path}: cores ({cores}) and processes ({processes}) must be equal: mcalflow's "
            f"workers are single-threaded (one process per core)")
    if kwargs.get("memory") is None:
        raise ClusterConfigError(f"{path}: memory (memory per job, e.g. 64GB) is required")


def _worker_prologue(kwargs: dict[str, Any]) -> None:
    """Export the workers' malloc and thread settings and Dask's slowed housekeeping
    (:data:`mcalflow.pipeline.cluster.HOUSEKEEPING`) first in every job script."""
    prologue = kwargs.get("job_script_prologue") or []
    if isinstance(prologue, str) or not isinstance(prologue, list):
        prologue = [prologue]
    environ = {**WORKER_THREAD_ENV, **WORKER_MALLOC_ENV}
    # Dask reads DASK_* values with ast.literal_eval, so a dict keeps the upper-case names
    value = "{" + ", ".join(f"'{k}': {v}" for k, v in environ.items()) + "}"
    # ${VAR:-...}: a value the site already exports wins, as on a LocalCluster
    housekeeping = [f'export {k}="${{{k}:-{v}}}"' for k, v in housekeeping_environ().items()]
    kwargs["job_script_prologue"] = [
        f'export DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON="{value}"', *housekeeping,
        *map(str, prologue)]


def _http_defaults(path: str, kwargs: dict[str, Any], warnings: list[str]) -> None:
    """Scheduler dashboard and worker HTTP servers on loopback unless the file says."""
    options = kwargs.get("scheduler_options") or {}
    if not isinstance(options, Mapping):
        raise ClusterConfigError(f"{path}: scheduler_options must be a mapping, got {options!r}")
    options = dict(options)
    dashboard = str(options.setdefault("dashboard_address", DEFAULT_DASHBOARD))
    try:
        warning = dashboard_warning(dashboard)
    except ValueError:
        raise ClusterConfigError(f"{path}: scheduler_options.dashboard_address must be "
                                 f"HOST:PORT, got {dashboard!r}") from None
    if warning:
        warnings.append(warning)
    kwargs["scheduler_options"] = options
    extra = kwargs.get("worker_extra_args") or []
    if isinstance(extra, str) or not isinstance(extra, list):
        raise ClusterConfigError(f"{path}: worker_extra_args must be a list, got {extra!r}")
    extra = [str(a) for a in extra]
    if not any(a.startswith(("--dashboard-address", "--no-dashboard")) for a in extra):
        extra += ["--dashboard-address", f"{LOOPBACK_HOST}:0"]
    kwargs["worker_extra_args"] = extra


def load_cluster_config(path: str) -> JobQueueConfig:
    """Read and check a ``--cluster`` YAML file, without starting anything.

    Parameters
    ----------
    path : str
        The file (format in this module's docstring; examples in ``deploy/slurm`` and
        ``deploy/pbs``).

    Returns
    -------
    JobQueueConfig

    Raises
    ------
    ClusterConfigError
        Unreadable or invalid YAML, an unknown kind or option, a bad value; one line.
    """
    data = _read_yaml(path)
    kind = data.pop("kind", None)
    if kind not in KINDS:
        raise ClusterConfigError(f"{path}: kind must be one of {', '.join(KINDS)}, got "
                                 f"{kind!r}")
    cls = _cluster_class(kind, path)
    sizes = [k for k in ("jobs", "workers", "adapt") if k in data]
    if len(sizes) > 1:
        raise ClusterConfigError(f"{path}: give one of jobs, workers and adapt, not "
                                 f"{' and '.join(sizes)}")
    jobs = _positive_int(path, "jobs", data.pop("jobs")) if "jobs" in data else None
    workers = _positive_int(path, "workers", data.pop("workers")) if "workers" in data else None
    adapt = data.pop("adapt", None)
    if adapt is not None:
        if not isinstance(adapt, Mapping) or set(adapt) - set(ADAPT_KEYS):
            raise ClusterConfigError(f"{path}: adapt must be a mapping of "
                                     f"{', '.join(ADAPT_KEYS)}, got {adapt!r}")
        adapt = dict(adapt)
    if not sizes:
        jobs = 1
    tls = _check_tls(path, data.pop("tls", True))

    allowed = _allowed_arguments(cls)
    for key in data:
        if key in MOVED:
            raise ClusterConfigError(f"{path}: write {MOVED[key]} instead of {key}")
        if key not in allowed:
            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ClusterConfigError(f"{path}: unknown {cls.__name__} option {key!r}{hint}")
    kwargs = dict(data)
    _threads(path, kwargs)
    warnings: list[str] = []
    _worker_prologue(kwargs)
    _http_defaults(path, kwargs, warnings)
    if tls is True:
        kwargs.setdefault("shared_temp_directory", DEFAULT_SHARED_TEMP)
    elif tls is False:
        warnings.append(f"mcalflow: warning: TLS off ({path}: tls: false): the scheduler "
                        f"accepts any connection, unauthenticated")
    return JobQueueConfig(path=path, kind=kind, kwargs=kwargs, jobs=jobs, workers=workers,
                          adapt=adapt, tls=tls, warnings=tuple(warnings))


def make_security(config: JobQueueConfig) -> Security | None:
    """The ``security`` argument of the cluster for ``config.tls``.

    Raises
    ------
    ClusterConfigError
        ``tls: true`` without the ``cryptography`` package.
    """
    # here, as in pipeline.cluster: the file is checked (load_cluster_config) before
    # anything starts, without distributed
    from distributed import Security

    if config.tls is False:
        return None
    if config.tls is True:
        try:
            return Security.temporary()
        except ImportError:
            raise ClusterConfigError(f"{config.path}: tls: true makes certificates with the "
                                     f"cryptography package: pip install 'mcalflow[hpc]', or "
                                     f"give tls: {{ca_file:, cert:, key:}}") from None
    files = config.tls
    cert, key = files["cert"], files.get("key")
    return Security(require_encryption=True, tls_ca_file=files["ca_file"],
                    tls_scheduler_cert=cert, tls_scheduler_key=key,
                    tls_worker_cert=cert, tls_worker_key=key,
                    tls_client_cert=cert, tls_client_key=key)


def make_cluster(config: JobQueueConfig, **overrides: Any) -> JobQueueCluster:
    """Construct the cluster (its scheduler starts here; no job is submitted yet).

    Parameters
    ----------
    config : JobQueueConfig
    **overrides
        Keyword arguments replacing the file's (e.g. ``scheduler_options`` in tests).

    Returns
    -------
    dask_jobqueue.SLURMCluster or dask_jobqueue.PBSCluster

    Raises
    ------
    ClusterConfigError
        A value the cluster class refuses (one line), or no shared_temp_directory.
    """
    kwargs = {**config.kwargs, **overrides}
    temp = kwargs.get("shared_temp_directory")
    if config.tls is True and temp:
        try:
            os.makedirs(os.path.expanduser(os.path.expandvars(temp)), mode=0o700,
                        exist_ok=True)
        except OSError as err:
            raise ClusterConfigError(f"{config.path}: cannot create shared_temp_directory "
                                     f"{temp}: {err.strerror or err}") from None
    security = make_security(config)
    try:
        return config.cluster_class(security=security, **kwargs)
    except (TypeError, ValueError, OSError) as err:
        raise ClusterConfigError(f"{config.path}: {config.cluster_class.__name__} refused "
                                 f"the options: {_one_line(err)}") from None


def start_cluster(config: JobQueueConfig, quiet: bool = False) -> JobQueueCluster:
    """Start the cluster of a ``--cluster`` file and submit its jobs.

    Parameters
    ----------
    config : JobQueueConfig
    quiet : bool
        Do not print what was submitted and where the scheduler listens (warnings are
        always printed, to stderr).

    Returns
    -------
    dask_jobqueue.JobQueueCluster
        Scaled (or adaptive); close it to cancel the jobs.

    Raises
    ------
    ClusterConfigError
        The batch system's submit command (``sbatch``, ``qsub``) is not on the PATH, or
        the options are refused.
    """
    submit = config.cluster_class.job_cls.submit_command.split()[0]
    if shutil.which(submit) is None:
        raise ClusterConfigError(f"{config.path}: kind {config.kind} submits jobs with "
                                 f"{submit}, which is not on the PATH of this machine")
    for warning in config.warnings:
        print(warning, file=sys.stderr, flush=True)
    cluster = make_cluster(config)
    try:
        if config.adapt is not None:
            cluster.adapt(**config.adapt)
        elif config.workers is not None:
            cluster.scale(n=config.workers)
        else:
            cluster.scale(jobs=config.jobs)
    except BaseException:
        cluster.close()
        raise
    if not quiet:
        print(f"mcalflow: {config.describe_scale()} requested; scheduler "
              f"{cluster.scheduler_address} (workers join as the queue starts the jobs)",
              flush=True)
    return cluster
