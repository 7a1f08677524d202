"""Cuts added on the page: checked at once, computed over the parts on the cluster.

A cut typed on the page is checked with the same parser as ``--cut``
(:func:`mcalflow.stats.cuts.check_cuts`); a bad one is refused with the parser's message
before anything runs. A good one is computed by the distributed summarize
(:func:`mcalflow.pipeline.run.summarize_catalog`: workers read the parts, the driver
adds sums), one request at a time in a background thread; a cut added while the run is
still measuring waits for the run to finish. Cuts are shared by every session of the
server. Saved cuts go to ``DIR/cuts.json`` (:mod:`mcalflow.pipeline.saved_cuts`, which
``mcalflow summarize`` reads) and their sums to ``DIR/cuts.nc``, so a dashboard opened
again shows them without re-reading the catalog (the cache is used only for the run it
was made from).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from mcalflow._xr import xr
from mcalflow.errors import CutError
from mcalflow.io.catalog import write_bytes_atomic
from mcalflow.pipeline.cluster import dask_client
from mcalflow.pipeline.live import run_key
from mcalflow.pipeline.run import summarize_catalog
from mcalflow.pipeline.saved_cuts import load_saved_cuts, save_cuts
from mcalflow.stats.cuts import check_cuts
from mcalflow.stats.sums import ShearSums

#: sums of the saved cuts, beside cuts.json
CUTS_NC = "cuts.nc"


@dataclass
class CutEntry:
    """One cut added on the page.

    Attributes
    ----------
    cut : str
        Its label (the expression as parsed).
    state : str
        ``waiting`` (for the run to finish), ``queued``, ``running``, ``done`` or ``failed``.
    sums : ShearSums or None
    error : str or None
    started : float or None
        ``time.monotonic()`` when its reduction started.
    seconds : float or None
        How long the reduction took.
    saved : bool
        In ``cuts.json``.
    """

    cut: str
    state: str
    sums: ShearSums | None = None
    error: str | None = None
    started: float | None = None
    seconds: float | None = None
    saved: bool = False

    def status(self) -> str:
        """A short text for a row that has no numbers yet."""
        if self.state == "running":
            took = time.monotonic() - (self.started or time.monotonic())
            return f"computing over the catalog parts on the cluster… {took:.0f} s"
        if self.state == "waiting":
            return "waiting for the run to finish (cuts are computed over the whole catalog)"
        if self.state == "queued":
            return "queued"
        return self.error or self.state


class ClientProvider:
    """The Dask client for cut reductions: one given, or started on first use.

    Parameters
    ----------
    client : distributed.Client, optional
        Use this one (e.g. the client of the run serving the page).
    options : dict, optional
        :func:`mcalflow.pipeline.cluster.dask_client` arguments for a client started
        when first needed (a LocalCluster by default).
    """

    def __init__(self, client=None, options: dict | None = None):
        self._client = client
        self._options = options or {}
        self._stack = contextlib.ExitStack()
        self._lock = threading.Lock()

    @property
    def link(self) -> str | None:
        """The Dask dashboard of the client, once there is one."""
        return getattr(self._client, "dashboard_link", None)

    def get(self):
        """The client (started now if needed)."""
        with self._lock:
            if self._client is None:
                self._client = self._stack.enter_context(
                    dask_client(**self._options, quiet=True))
                print(f"mcalflow dashboard: cuts are computed on Dask, dashboard "
                      f"{self._client.dashboard_link}", flush=True)
            return self._client

    def close(self) -> None:
        """Stop a client started here."""
        self._stack.close()


class CutStore:
    """The cuts added on the page of one run directory (shared by all sessions).

    Parameters
    ----------
    out : str
        Run directory.
    provider : ClientProvider
    summarize : callable, optional
        ``summarize(out, cuts, client=...) -> (ShearSums, shear)``; default
        :func:`mcalflow.pipeline.run.summarize_catalog`.
    """

    def __init__(self, out: str, provider: ClientProvider, summarize=None):
        self.out = out
        self.provider = provider
        self._summarize = summarize
        self._lock = threading.Lock()
        self._entries: dict[str, CutEntry] = {}
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcalflow-cuts")
        self.version = 0
        self.load_error: str | None = None
        self._load_saved()

    # --- reading and saving ---------------------------------------------------------
    def _load_saved(self) -> None:
        try:
            cuts = load_saved_cuts(self.out)
        except ValueError as err:
            self.load_error = str(err)
            return
        cached = self._read_cache()
        for cut in cuts:
            label = check_cuts([cut])[0].label
            sums = cached.get(label)
            self._entries[label] = CutEntry(label, "done" if sums is not None else "waiting",
                                            sums=sums, saved=True)

    def _read_cache(self) -> dict[str, ShearSums]:
        path = os.path.join(self.out, CUTS_NC)
        try:
            sums = ShearSums.open(path)
        except (OSError, ValueError):
            return {}
        if sums.dataset.attrs.pop("run_key", None) != run_key(self.out):
            return {}
        return {c: sums.sel_cut(c) for c in sums.cuts}

    def save(self) -> str:
        """Write every added cut to ``cuts.json`` and the computed ones' sums to ``cuts.nc``.

        Returns
        -------
        str
            Path of ``cuts.json``.
        """
        with self._lock:
            entries = [e for e in self._entries.values() if e.state != "failed"]
            path = save_cuts(self.out, [e.cut for e in entries])
            done = [e.sums.dataset for e in entries if e.sums is not None]
            if done:
                ds = xr.concat(done, dim="cut", data_vars="all", coords="minimal",
                               compat="override", join="outer", fill_value=0)
                ds.attrs = {**done[0].attrs, "run_key": run_key(self.out) or ""}
                write_bytes_atomic(os.path.join(self.out, CUTS_NC),
                                   ShearSums(ds).to_netcdf())
            for e in entries:
                e.saved = True
            self.version += 1
        return path

    # --- adding -----------------------------------------------------------------
    def entries(self) -> list[CutEntry]:
        """The added cuts, in order (copies)."""
        with self._lock:
            return [CutEntry(**vars(e)) for e in self._entries.values()]

    def check(self, expr: str, taken: list[str] = ()) -> list[str]:
        """Labels of the cuts in ``expr`` (one cut), or CutError with the parser's message.

        Raises
        ------
        CutError
            An invalid or unsafe cut, or one already shown (``taken``: the run's cuts).
        """
        if not expr or not expr.strip():
            raise CutError("type a cut expression, e.g. 's2n > 15 & flags == 0'", "")
        label = check_cuts([expr])[0].label
        with self._lock:
            if label in self._entries or label in taken:
                raise CutError(f"cut {label!r} is already in the table", label, label)
        return [label]

    def add(self, labels: list[str], run_done: bool) -> None:
        """Add checked cuts (one reduction for all of them); start now if the run is done."""
        with self._lock:
            new = [c for c in labels if c not in self._entries]
            for c in new:
                self._entries[c] = CutEntry(c, "queued" if run_done else "waiting")
            self.version += 1
        if run_done and new:
            self._pool.submit(self._compute, new)

    def poll(self, run_done: bool) -> None:
        """Start the cuts that waited for the run, once it is done (cheap to call often)."""
        if not run_done:
            return
        with self._lock:
            waiting = [e.cut for e in self._entries.values() if e.state == "waiting"]
            for c in waiting:
                self._entries[c].state = "queued"
            if waiting:
                self.version += 1
        if waiting:
            self._pool.submit(self._compute, waiting)

    def _set(self, cuts, **fields) -> None:
        with self._lock:
            for c in cuts:
                for k, v in fields.items():
                    setattr(self._entries[c], k, v)
            self.version += 1

    def _compute(self, cuts: list[str]) -> None:
        t0 = time.monotonic()
        self._set(cuts, state="running", started=t0)
        try:
            summarize = self._summarize
            if summarize is None:
                summarize = summarize_catalog
            sums, _ = summarize(self.out, cuts, client=self.provider.get())
        except Exception as err:  # noqa: BLE001 - shown on the page, one line
            self._set(cuts, state="failed", error=f"failed: {' '.join(str(err).split())}")
            return
        seconds = time.monotonic() - t0
        with self._lock:
            for c in cuts:
                e = self._entries[c]
                e.state, e.sums, e.seconds = "done", sums.sel_cut(c), seconds
            self.version += 1

    def close(self) -> None:
        """Stop the background thread (a running reduction finishes first)."""
        self._pool.shutdown(wait=False, cancel_futures=True)
