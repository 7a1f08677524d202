"""What a run shows: the summary (``summary.json``), the printed table and the figure.

Everything here is computed from reduced sums (:class:`~mcalflow.stats.sums.ShearSums`
and :class:`~mcalflow.stats.report.RunReport`), never from catalog rows.
"""

from __future__ import annotations

import json
import os
import threading

import numpy as np

from mcalflow.io.catalog import write_bytes_atomic
from mcalflow.stats.bias import paired_mc
from mcalflow.stats.estimate import format_table
from mcalflow.stats.report import RunReport
from mcalflow.stats.sums import ShearSums

#: columns of the per-cut table printed by `mcalflow run` / `summarize`
SUMMARY_COLUMNS = ("N", "R11", "R22", "RS11", "RS22", "g1", "g1_err", "g2", "g2_err")


def summarize_sums(sums: ShearSums, shear=None) -> dict:
    """Estimates (and paired m, c) of reduced sums as plain JSON-able data."""
    out = {}
    if sums.has_half:
        for corr in (True, False):
            key = "selection_corrected" if corr else "uncorrected"
            out[f"mc_{key}"] = paired_mc(sums, shear, correct_selection=corr).reset_index(
            ).to_dict(orient="records")
        out["true_shear"] = list(shear)
    else:
        out["estimates"] = sums.estimate().reset_index().to_dict(orient="records")
    return out


def format_summary(sums: ShearSums, shear=None) -> str:
    """The table printed at the end of a run (per cut; m and c for paired runs)."""
    lines = []
    if sums.has_half:
        for h in ("plus", "minus"):
            sub = ShearSums(sums.dataset.sel(half=h, drop=True))
            lines.append(f"-- {h} half --")
            lines.append(format_table(sub.estimate(), SUMMARY_COLUMNS))
        for corr in (True, False):
            mc = paired_mc(sums, shear, correct_selection=corr)
            label = "with" if corr else "WITHOUT"
            lines.append(f"-- m and c, {label} selection correction (g_true = {tuple(shear)}) --")
            lines.append(_format_mc(mc))
    else:
        lines.append(format_table(sums.estimate(), SUMMARY_COLUMNS))
        lines.append("-- without selection correction --")
        lines.append(format_table(sums.estimate(correct_selection=False),
                                  [c for c in SUMMARY_COLUMNS if not c.startswith("RS")]))
    return "\n".join(lines)


def _format_mc(mc) -> str:
    rows = [f"{'cut':<44}{'m':>11}{'+/-':>10}{'c1':>11}{'+/-':>10}{'c2':>11}{'+/-':>10}"]
    for cut, r in mc.iterrows():
        rows.append(f"{str(cut)[:43]:<44}{r['m']:11.2e}{r['m_err']:10.1e}{r['c1']:11.2e}"
                    f"{r['c1_err']:10.1e}{r['c2']:11.2e}{r['c2_err']:10.1e}")
    return "\n".join(rows)


_prefetch: threading.Thread | None = None
_prefetch_lock = threading.Lock()


def prefetch_figure_modules() -> threading.Thread:
    """Import the outputs' modules (matplotlib, ~0.45 s; h5netcdf and h5py, sums.nc's
    writer, 0.05 s) and draw a first, tiny figure (fonts, text layout: 0.1 s more on a
    first draw) in a daemon thread, for a driver that waits meanwhile; join it before
    :func:`write_outputs`. Once per process: later
    calls return the same thread (``mcalflow run`` starts it while the workers' server
    finishes loading, before the workers measure; :func:`~mcalflow.pipeline.run.run_survey`
    calls it again). These share no module with what a run imports meanwhile (Dask's
    dashboard and Bokeh, on a first view of it: the stdlib's ``shlex`` only), so the
    thread does not race the caller's imports.

    Returns
    -------
    threading.Thread
    """
    global _prefetch

    def load() -> None:
        import h5netcdf  # noqa: F401 - sums.nc's writer (ShearSums.to_netcdf)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        import mcalflow.pipeline.plots  # noqa: F401

        fig = Figure(figsize=(1, 1))
        fig.subplots().set(title="t", xlabel="x")
        FigureCanvasAgg(fig).draw()

    with _prefetch_lock:
        if _prefetch is None:
            _prefetch = threading.Thread(target=load, name="mcalflow-figure-imports",
                                         daemon=True)
            _prefetch.start()
        return _prefetch


def write_outputs(out: str, sums: ShearSums, report: RunReport, summary: dict,
                  shear=None) -> dict:
    """Write ``sums.nc``, ``summary.png`` and ``summary.json`` (atomically) into ``out``.

    ``summary`` gains the flag counts and the figure path; it is returned.
    """
    from mcalflow.pipeline.plots import plot_run  # matplotlib (~1 s) only for the figure

    write_bytes_atomic(os.path.join(out, "sums.nc"), sums.to_netcdf())
    summary["flag_counts"] = report.flag_counts()
    summary["figure"] = plot_run(out, sums, report, shear)
    text = json.dumps(summary, indent=2, default=_json_default)
    write_bytes_atomic(os.path.join(out, "summary.json"), text.encode())
    return summary


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)
