"""What the dashboard knows about a run directory, read from its sums only.

Sources, best first: ``progress.npz`` (the live totals of :mod:`mcalflow.pipeline.live`,
shear sums and report, final at the end of a run) when it belongs to the ``run.json``
in the directory; else ``sums.nc`` with ``summary.json`` (a run finished before live
totals existed: no histograms or flag counts by type). Nothing here reads a catalog
part: one refresh costs O(patches x cuts), whatever the number of parts.

:class:`RunWatcher` re-reads only when a file's size or modification time changed, so
any number of browser sessions polling it every second cost one ``stat`` per file.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from mcalflow.pipeline.live import PROGRESS_FILE, Progress, read_progress, run_key
from mcalflow.stats.report import RunReport
from mcalflow.stats.sums import ShearSums

#: files whose changes make the watcher read again
WATCHED = ("run.json", PROGRESS_FILE, "sums.nc", "summary.json")


@dataclass(frozen=True, eq=False)
class RunView:
    """One snapshot of a run directory.

    Attributes
    ----------
    out : str
        Run directory.
    state : str
        ``empty`` (no ``run.json``), ``waiting`` (planned, nothing measured yet),
        ``running``, ``done``, ``failed`` or ``stopped`` (the driver is gone).
    run : dict or None
        ``run.json``.
    summary : dict or None
        ``summary.json`` (finished runs).
    sums : ShearSums or None
    report : RunReport or None
    progress : Progress or None
        The live file, when it belongs to this run.
    centers : ndarray (npatch, 2) or None
        Sky patch centres (ra, dec), degrees.
    version : tuple
        Changes whenever any watched file changes.
    """

    out: str
    state: str
    run: dict | None = None
    summary: dict | None = None
    sums: ShearSums | None = None
    report: RunReport | None = None
    progress: Progress | None = None
    centers: np.ndarray | None = None
    version: tuple = ()

    @property
    def shear(self) -> tuple | None:
        """True shear of the plus half of a paired run."""
        shear = (self.run or {}).get("shear")
        return tuple(shear) if shear else None

    @property
    def paired(self) -> bool:
        return self.sums is not None and self.sums.has_half

    @property
    def parts_total(self) -> int:
        return int((self.run or {}).get("parts") or 0)

    @property
    def objects_total(self) -> int:
        run = self.run or {}
        return int(run.get("objects") or sum((run.get("sizes") or {}).values()))

    @property
    def parts_done(self) -> int:
        if self.progress is not None:
            return self.progress.parts_done
        return int((self.summary or {}).get("parts") or 0)

    @property
    def objects_done(self) -> int:
        if self.progress is not None:
            return self.progress.objects_done
        return int((self.summary or {}).get("objects") or 0)

    @property
    def elapsed(self) -> float | None:
        """Seconds of measuring so far (or in all, for a finished run)."""
        if self.summary is not None and self.state == "done":
            return float(self.summary.get("seconds") or 0.0)
        if self.progress is not None:
            rec = self.progress.record
            end = time.time() if self.state == "running" else rec.updated
            return max(0.0, end - rec.started)
        return None

    @property
    def rate(self) -> float | None:
        """Objects per second."""
        if self.summary is not None and self.state == "done":
            return self.summary.get("objects_per_second")
        elapsed = self.elapsed
        if not elapsed or not self.objects_done:
            return None
        return self.objects_done / elapsed

    @property
    def eta(self) -> float | None:
        """Seconds left at the current rate (None when unknown, 0 when done)."""
        if self.state == "done":
            return 0.0
        rate = self.rate
        if self.state != "running" or not rate:
            return None
        return max(0.0, (self.objects_total - self.objects_done) / rate)

    @property
    def dask_dashboard(self) -> str | None:
        return self.progress.record.dask_dashboard if self.progress is not None else None


def _stat(path: str) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size


def _read_json(path: str) -> dict | None:
    try:
        with open(path) as fh:
            data = json.load(fh)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _driver_gone(progress: Progress) -> bool:
    """The driver of a ``running`` record is known to be dead (same host, no pid)."""
    rec = progress.record
    if rec.host != socket.gethostname() or not rec.pid:
        return False
    try:
        os.kill(rec.pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


def load_view(out: str, version: tuple = ()) -> RunView:
    """Read a run directory's sums, report and progress (see the module docstring)."""
    run = _read_json(os.path.join(out, "run.json"))
    if run is None:
        return RunView(out, "empty", version=version)
    progress = None
    try:
        progress = read_progress(os.path.join(out, PROGRESS_FILE))
    except (OSError, ValueError, KeyError, TypeError):
        progress = None  # absent, being replaced, or not this version's file
    if progress is not None and progress.record.run_key != run_key(out):
        progress = None  # left over from an earlier run in this directory
    summary = _read_json(os.path.join(out, "summary.json"))
    if progress is not None:
        state = progress.record.state
        if state == "running" and _driver_gone(progress):
            state = "stopped"
        if state == "done" and summary is None:
            state = "running"  # the last totals are in; summary.json follows
        return RunView(out, state, run, summary if state == "done" else None, progress.sums,
                       progress.report, progress, progress.centers, version)
    sums = None
    if summary is not None:
        try:
            sums = ShearSums.open(os.path.join(out, "sums.nc"))
        except (OSError, ValueError):
            sums = None
    if sums is None:
        return RunView(out, "waiting", run, version=version)
    return RunView(out, "done", run, summary, sums, None, None, None, version)


class RunWatcher:
    """The latest :class:`RunView` of a run directory, re-read only when files change.

    Parameters
    ----------
    out : str
        Run directory.
    min_interval : float
        Seconds between two checks of the files (calls in between return the last view).
    """

    def __init__(self, out: str, min_interval: float = 0.5):
        self.out = out
        self.min_interval = float(min_interval)
        self._lock = threading.Lock()
        self._view: RunView | None = None
        self._checked = 0.0

    def current(self) -> RunView:
        """The view of the directory as it is now."""
        with self._lock:
            now = time.monotonic()
            if self._view is not None and now - self._checked < self.min_interval:
                return self._view
            self._checked = now
            version = tuple(_stat(os.path.join(self.out, name)) for name in WATCHED)
            view = self._view
            if view is None or version != view.version:
                self._view = load_view(self.out, version)
            elif view.state == "running" and view.progress is not None and \
                    _driver_gone(view.progress):
                self._view = replace(view, state="stopped")
            return self._view
