"""Live progress of a run: the totals merged so far, in ``DIR/progress.npz``.

While a run measures, the driver gathers each task's :class:`~mcalflow.pipeline.graph.Totals`
(shear sums and report counts, O(patches x cuts) in size) as it lands, adds it to one
running total and, at most every :data:`PROGRESS_INTERVAL` seconds, replaces
``progress.npz`` atomically. Nothing grows with the objects or the parts: the driver holds
one running total and the task futures it already had. The dashboard
(:mod:`mcalflow.dashboard`) reads this file, never the catalog.

The run's result does not depend on the order in which tasks finish: it is a separate
fixed-order tree reduction of the same task results on the cluster, grouped exactly as
the ``dask.bag`` reduction of :func:`~mcalflow.pipeline.graph.build_graph`
(:data:`SPLIT_EVERY` consecutive results per node), so its sums are bitwise those of the
graph computed in one piece. At the end ``progress.npz`` holds those final totals (state
``done``), so a finished run keeps its flag counts and histograms beside ``sums.nc``.

File layout: a NumPy ``.npz`` (read with ``allow_pickle=False``) of the variables and
coordinates of the ShearSums (``sums/<name>``) and of the RunReport (``report/<name>``),
the sky patch centres ``centers`` (ra, dec in degrees; when the run has them) and
``header``, the UTF-8 JSON of the dims, attributes and :class:`ProgressRecord`. Not
netCDF: writing the ~30 variables with h5netcdf took 0.3-0.6 s, too long to repeat every
second on a driver; this takes milliseconds, and reading likewise.
"""

from __future__ import annotations

import hashlib
import io
import json
import operator
import os
import socket
import time
import zipfile
from dataclasses import asdict, dataclass, field, replace
from functools import reduce

import numpy as np

from mcalflow._xr import xr
from mcalflow.errors import InputError
from mcalflow.io.catalog import write_bytes_atomic
from mcalflow.pipeline.graph import SumsSpec, Totals, build_graph, run_task
from mcalflow.stats.report import RunReport
from mcalflow.stats.sums import ShearSums

#: file of the live totals in a run directory
PROGRESS_FILE = "progress.npz"
#: seconds between two writes of the progress file: a write costs milliseconds (it does
#: not grow with the objects), so once a second keeps the page live at a negligible cost
PROGRESS_INTERVAL = 1.0
#: results per node of the final tree reduction, as ``build_graph``'s ``split_every``
SPLIT_EVERY = 8


@dataclass(frozen=True)
class ProgressRecord:
    """Where a run is (stored as JSON in ``progress.npz``).

    Attributes
    ----------
    state : str
        ``running``, ``done`` or ``failed``.
    run_key : str
        :func:`run_key` of the ``run.json`` the run wrote; a file with another key is
        left over from an earlier run in the same directory.
    started, updated : float
        Unix times of the start of measuring and of this record.
    tasks_done, tasks_total : int
        Tasks of the graph finished / planned.
    parts_total, objects_total : int
        Planned parts and objects (done counts are in the report).
    dask_dashboard : str or None
        Link to the Dask dashboard of the run's cluster.
    pid : int
        Process id of the driver.
    host : str
        Host name of the driver.
    error : str or None
        Why a failed run stopped.
    """

    state: str
    run_key: str
    started: float
    updated: float
    tasks_done: int
    tasks_total: int
    parts_total: int
    objects_total: int
    dask_dashboard: str | None = None
    pid: int = field(default_factory=os.getpid)
    host: str = field(default_factory=socket.gethostname)
    error: str | None = None


@dataclass(frozen=True, eq=False)
class Progress:
    """The content of ``progress.npz``.

    Attributes
    ----------
    sums : ShearSums
    report : RunReport
    record : ProgressRecord
    centers : ndarray (npatch, 2) or None
        Sky patch centres (ra, dec) in degrees.
    """

    sums: ShearSums
    report: RunReport
    record: ProgressRecord
    centers: np.ndarray | None = None

    @property
    def parts_done(self) -> int:
        """Parts summed so far (measured now or read back)."""
        return int(self.report.dataset["parts"])

    @property
    def objects_done(self) -> int:
        """Objects of the parts summed so far."""
        return int(self.report.dataset["nobj"])


def run_key(out: str) -> str | None:
    """A short hash of ``out/run.json`` (None when there is none)."""
    try:
        with open(os.path.join(out, "run.json"), "rb") as fh:
            return hashlib.blake2b(fh.read(), digest_size=8).hexdigest()
    except OSError:
        return None


def centers_radec(centers: np.ndarray | None) -> np.ndarray | None:
    """Unit-vector patch centres ``(K, 3)`` as ``(K, 2)`` ra, dec in degrees."""
    if centers is None:
        return None
    c = np.asarray(centers, dtype=np.float64)
    dec = np.degrees(np.arcsin(np.clip(c[:, 2], -1.0, 1.0)))
    ra = np.degrees(np.arctan2(c[:, 1], c[:, 0])) % 360.0
    return np.column_stack([ra, dec])


def _pack(ds: xr.Dataset, prefix: str, arrays: dict) -> dict:
    """Put the variables of ``ds`` in ``arrays``; return their dims, roles and attrs."""
    meta = {"vars": {}, "attrs": dict(ds.attrs)}
    for name, var in ds.variables.items():
        values = np.asarray(var.values)
        text = values.dtype == object
        arrays[f"{prefix}/{name}"] = values.astype(str) if text else values
        meta["vars"][str(name)] = {"dims": list(var.dims), "coord": name in ds.coords,
                                   "text": bool(text)}
    return meta


def _unpack(meta: dict, prefix: str, arrays) -> xr.Dataset:
    data, coords = {}, {}
    for name, info in meta["vars"].items():
        values = arrays[f"{prefix}/{name}"]
        values = values.astype(object) if info["text"] else values
        (coords if info["coord"] else data)[name] = (tuple(info["dims"]), values)
    return xr.Dataset(data, coords=coords, attrs=meta["attrs"])


def progress_bytes(progress: Progress) -> bytes:
    """``progress`` as the bytes of a ``.npz`` file (the layout of the module docstring)."""
    arrays: dict[str, np.ndarray] = {}
    header = {"sums": _pack(progress.sums.dataset, "sums", arrays),
              "report": _pack(progress.report.dataset, "report", arrays),
              "record": asdict(progress.record)}
    if progress.centers is not None:
        arrays["centers"] = np.asarray(progress.centers, dtype=np.float64)
    arrays["header"] = np.frombuffer(json.dumps(header, default=_plain).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _plain(x):
    return x.item() if isinstance(x, np.generic) else str(x)


def write_progress(out: str, progress: Progress) -> str:
    """Replace ``out/progress.npz`` atomically; returns its path."""
    return write_bytes_atomic(os.path.join(out, PROGRESS_FILE), progress_bytes(progress))


def read_progress(path: str) -> Progress:
    """Read a progress file written by :func:`write_progress`.

    Raises
    ------
    OSError, ValueError
        When the file is missing or not a progress file.
    """
    with open(path, "rb") as fh:
        data = fh.read()
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
            header = json.loads(arrays["header"].tobytes())
            sums = _unpack(header["sums"], "sums", arrays)
            report = _unpack(header["report"], "report", arrays)
            centers = arrays["centers"] if "centers" in arrays.files else None
    except (KeyError, TypeError, ValueError, zipfile.BadZipFile) as err:  # also JSON errors
        raise InputError(f"{path} is not an mcalflow progress file ({err})") from None
    return Progress(ShearSums(sums), RunReport(report), ProgressRecord(**header["record"]),
                    centers)


class ProgressWriter:
    """Adds task totals as they land and writes ``progress.npz`` every ``interval`` s.

    Parameters
    ----------
    out : str
        Run directory (its ``run.json`` is already written).
    plan : RunPlan
    sums_spec : SumsSpec
    dask_dashboard : str, optional
    interval : float
        Seconds between writes.
    """

    def __init__(self, out: str, plan, sums_spec: SumsSpec, dask_dashboard: str | None = None,
                 interval: float = PROGRESS_INTERVAL):
        self.out = out
        self.interval = float(interval)
        now = time.time()
        self.record = ProgressRecord(
            state="running", run_key=run_key(out) or "", started=now, updated=now,
            tasks_done=0, tasks_total=len(plan.tasks), parts_total=plan.n_parts,
            objects_total=plan.n_objects, dask_dashboard=dask_dashboard)
        self.centers = centers_radec(plan.centers)
        half = any(inp.half is not None for inp in plan.inputs)
        self.totals = Totals(
            ShearSums.empty(list(sums_spec.cuts), step=sums_spec.step, half=half,
                            npatch=sums_spec.npatch),
            RunReport.empty(sums_spec.npatch))
        self._written = 0.0
        self.write()

    def add(self, totals: Totals) -> None:
        """Add the totals of one finished task; write when ``interval`` has passed."""
        self.totals = self.totals + totals
        self.record = replace(self.record, tasks_done=self.record.tasks_done + 1)
        if time.monotonic() - self._written >= self.interval:
            self.write()

    def write(self) -> None:
        """Write the totals so far now."""
        self.record = replace(self.record, updated=time.time())
        write_progress(self.out, Progress(self.totals.sums, self.totals.report, self.record,
                                          self.centers))
        self._written = time.monotonic()

    def finish(self, totals: Totals) -> None:
        """Write the run's final totals (state ``done``)."""
        self.totals = totals
        self.record = replace(self.record, state="done", tasks_done=self.record.tasks_total)
        self.write()

    def fail(self, error: BaseException) -> None:
        """Record that the run stopped (best effort: never raises)."""
        self.record = replace(self.record, state="failed",
                              error=f"{type(error).__name__}: {error}"[:500])
        try:
            self.write()
        except Exception:  # noqa: BLE001 - the run's own error matters, not this one
            pass


def compute_live(plan, config, sums_spec: SumsSpec, out: str, client=None,
                 progress: bool = False, interval: float = PROGRESS_INTERVAL) -> Totals:
    """Measure the tasks of ``plan`` and return their totals, writing ``progress.npz``.

    With a distributed ``client`` every task is a future whose totals the driver adds to
    the live file as it lands; the returned totals come from a fixed-order tree on the
    cluster (see the module docstring). Without a client the graph of
    :func:`~mcalflow.pipeline.graph.build_graph` runs on the default scheduler as one
    piece and ``progress.npz`` is written at the start and the end only.

    Parameters
    ----------
    plan : RunPlan
    config : MetacalConfig
    sums_spec : SumsSpec
    out : str
        Run directory.
    client : distributed.Client, optional
    progress : bool
        Show a progress bar (objects).
    interval : float
        Seconds between writes of ``progress.npz``.

    Returns
    -------
    Totals
    """
    link = getattr(client, "dashboard_link", None) if client is not None else None
    writer = ProgressWriter(out, plan, sums_spec, link, interval)
    try:
        if client is None:
            from mcalflow.pipeline.run import compute  # a cycle: run imports this module

            totals = compute(build_graph(plan.tasks, plan.layout, config, sums_spec), None,
                             progress)
        else:
            totals = _stream(plan, config, sums_spec, client, writer, progress)
    except BaseException as err:
        writer.fail(err)
        raise
    writer.finish(totals)
    return totals


def _stream(plan, config, sums_spec: SumsSpec, client, writer: ProgressWriter,
            progress: bool) -> Totals:
    # here, not at the top: the dashboard reads this module's progress files and needs
    # neither distributed (~0.6 s) nor tqdm
    from distributed import as_completed
    from tqdm import tqdm

    leaves = client.map(run_task, plan.tasks, layout=plan.layout, config=config,
                        spec=sums_spec, pure=False)
    final = tree_reduce(leaves, lambda group: client.submit(_add_all, *group, pure=False))
    bar = tqdm(total=plan.n_objects, unit="obj", disable=not progress, smoothing=0.1)
    try:
        for future in as_completed(leaves):
            totals = future.result()  # raises the task's error
            writer.add(totals)
            bar.update(int(totals.report.dataset["nobj"]))
            future.release()  # the tree holds it until consumed; we no longer need it
        del leaves
        return final.result()
    except BaseException:
        client.cancel([final])
        raise
    finally:
        bar.close()


def _add_all(*items: Totals) -> Totals:
    return reduce(operator.add, items)


def tree_reduce(items: list, combine):
    """Combine ``items`` in consecutive groups of :data:`SPLIT_EVERY`, level by level.

    The grouping of ``dask.bag``'s ``reduction(split_every=8)``: while more than
    ``SPLIT_EVERY`` remain, each group of consecutive items becomes one; the last
    (at most ``SPLIT_EVERY``) are combined at the top.
    """
    items = list(items)
    while len(items) > SPLIT_EVERY:
        items = [combine(items[i:i + SPLIT_EVERY]) for i in range(0, len(items), SPLIT_EVERY)]
    return combine(items)
