"""The dashboard's tables as HTML: shear per cut, m and c, flag counts, progress.

Pure functions from sums (:class:`~mcalflow.stats.sums.ShearSums`,
:class:`~mcalflow.stats.report.RunReport`) to HTML strings; no web framework here. Every
number cell carries its full-precision value in ``data-value`` (and ``title``, so a
pointer shows it), the displayed text is rounded. Cut expressions are escaped (they hold
``&``, ``<`` and ``>``).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mcalflow.flags import FLAG_NAMES
from mcalflow.pipeline.report import summarize_sums
from mcalflow.stats.report import FTYPES, RunReport
from mcalflow.stats.sums import ShearSums

#: (column, label, error column) of the shear-per-cut table
CUT_COLUMNS = (("N", "N", None), ("R11", "&lt;R<sub>11</sub>&gt;", None),
               ("R22", "&lt;R<sub>22</sub>&gt;", None), ("RS11", "&lt;R<sub>S,11</sub>&gt;", None),
               ("RS22", "&lt;R<sub>S,22</sub>&gt;", None), ("g1", "g<sub>1</sub>", "g1_err"),
               ("g2", "g<sub>2</sub>", "g2_err"))
#: (column, label, error column) of the m and c table
MC_COLUMNS = (("m", "m", "m_err"), ("c1", "c<sub>1</sub>", "c1_err"),
              ("c2", "c<sub>2</sub>", "c2_err"))


@dataclass(frozen=True)
class CutRows:
    """Estimates of one set of sums, ready for the tables.

    Attributes
    ----------
    source : str
        ``run`` (the run's own cuts), ``added`` (this session) or ``saved``.
    estimates : list of dict
        Per cut (and half): ``cut``, ``half`` (None unpaired) and the columns of
        :meth:`ShearSums.estimate`.
    mc : dict or None
        ``{"selection_corrected": [...], "uncorrected": [...]}`` records of
        :func:`~mcalflow.stats.bias.paired_mc` (paired runs).
    """

    source: str
    estimates: list[dict]
    mc: dict | None = None


def cut_rows(sums: ShearSums, shear=None, source: str = "run") -> CutRows:
    """Estimates per cut (per half) and, for paired sums, m and c with and without R_S.

    The m and c records are those of :func:`mcalflow.pipeline.report.summarize_sums`,
    which writes ``summary.json``, so the page shows the summary's numbers.
    """
    est = sums.estimate().reset_index()
    if "half" not in est:
        est.insert(0, "half", None)
    records = est.to_dict(orient="records")
    mc = None
    if sums.has_half:
        summary = summarize_sums(sums, shear)
        mc = {"selection_corrected": summary["mc_selection_corrected"],
              "uncorrected": summary["mc_uncorrected"]}
    return CutRows(source, records, mc)


def fmt(value, err: bool = False) -> str:
    """A number as shown: integers plainly, floats in 4 (errors 2) significant digits."""
    if value is None:
        return "–"
    if isinstance(value, int | np.integer):
        return f"{int(value):d}"
    x = float(value)
    if not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return f"{x:.1e}" if err else f"{x: .4e}".strip()


def _num(col: str, value, err=None) -> str:
    full = "" if value is None else repr(_plain(value))
    text = html.escape(fmt(value))
    attrs = f'data-col="{col}" data-value="{html.escape(full)}" title="{html.escape(full)}"'
    if err is not None:
        attrs += f' data-err="{html.escape(repr(_plain(err)))}"'
        text += f' <span class="err">± {html.escape(fmt(err, err=True))}</span>'
    return f'<td class="num" {attrs}>{text}</td>'


def _plain(value):
    if isinstance(value, np.integer | int):
        return int(value)
    return float(value)


def _source_badge(source: str) -> str:
    if source == "run":
        return ""
    return f' <span class="badge badge-{source}">{source}</span>'


def cuts_table(groups: list[CutRows], pending: list[tuple[str, str]] = ()) -> str:
    """The shear-per-cut table of several sets of rows (the run's first).

    Parameters
    ----------
    groups : list of CutRows
    pending : list of (cut, status text)
        Cuts being computed, shown as rows with their status.
    """
    paired = any(r["half"] is not None for g in groups for r in g.estimates)
    head = "<th>cut</th>" + ("<th>half</th>" if paired else "")
    head += "".join(f"<th>{label}</th>" for _, label, _ in CUT_COLUMNS)
    rows = []
    for group in groups:
        for r in group.estimates:
            cut = html.escape(str(r["cut"]))
            half = "" if r["half"] is None else html.escape(str(r["half"]))
            cells = f'<td class="cut">{cut}{_source_badge(group.source)}</td>'
            if paired:
                cells += f"<td>{half}</td>"
            for col, _, err in CUT_COLUMNS:
                cells += _num(col, r.get(col), None if err is None else r.get(err))
            rows.append(f'<tr data-cut="{cut}" data-half="{half}" data-source="{group.source}">'
                        f"{cells}</tr>")
    ncol = len(CUT_COLUMNS) + 1 + paired
    for cut, status in pending:
        rows.append(f'<tr class="pending" data-cut="{html.escape(cut)}" data-source="pending">'
                    f'<td class="cut">{html.escape(cut)}</td><td colspan="{ncol - 1}">'
                    f'<span class="spinner"></span> {html.escape(status)}</td></tr>')
    return (f'<table class="mcal-table" id="cuts-table"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(rows)}</tbody></table>')


def mc_table(groups: list[CutRows], shear) -> str:
    """m and c per cut, with and without the selection response (paired runs)."""
    head = ("<tr><th rowspan=2>cut</th><th colspan=3>with R<sub>S</sub></th>"
            "<th colspan=3>without R<sub>S</sub></th></tr><tr>"
            + "".join(f"<th>{label}</th>" for _, label, _ in MC_COLUMNS) * 2 + "</tr>")
    rows = []
    for group in groups:
        if group.mc is None:
            continue
        corr, unc = group.mc["selection_corrected"], group.mc["uncorrected"]
        for a, b in zip(corr, unc, strict=True):
            cut = html.escape(str(a["cut"]))
            cells = f'<td class="cut">{cut}{_source_badge(group.source)}</td>'
            for rec, tag in ((a, "rs"), (b, "nors")):
                for col, _, err in MC_COLUMNS:
                    cells += _num(f"{col}_{tag}", rec[col], rec[err])
            rows.append(f'<tr data-cut="{cut}" data-source="{group.source}">{cells}</tr>')
    g = ", ".join(f"{x:g}" for x in shear) if shear else "?"
    return (f'<table class="mcal-table" id="mc-table"><caption>g<sub>true</sub> = ({g}) '
            f'for the plus half; m = (g<sub>+</sub> − g<sub>−</sub>)/(2 g<sub>true</sub>) − 1, '
            f'c = (g<sub>+</sub> + g<sub>−</sub>)/2</caption><thead>{head}</thead>'
            f'<tbody>{"".join(rows)}</tbody></table>')


def flags_frame(report: RunReport) -> pd.DataFrame:
    """Objects per flag bit (rows: named bits set somewhere) and type (columns)."""
    ds = report.dataset
    bits = ds["flag_bits"].transpose("ftype", "bit").values  # [ftype, bit]
    used = np.flatnonzero(bits.sum(axis=0))
    names = [FLAG_NAMES.get(1 << int(b), f"BIT{b}") for b in used]
    frame = pd.DataFrame(bits[:, used].T, index=pd.Index(names, name="bit"),
                         columns=[str(f) for f in ds["ftype"].values])
    return frame[list(FTYPES)]


def flags_table(report: RunReport | None) -> str:
    """Flag counts by bit and type, with the objects flagged at all on top."""
    if report is None:
        return ('<p class="note">No report in this run directory (it was written before '
                'live totals existed): flag counts by type need a re-run.</p>')
    frame = flags_frame(report)
    ds = report.dataset
    head = "<th>bit</th>" + "".join(f"<th>{html.escape(c)}</th>" for c in frame.columns)
    total = int(ds["nobj"])
    flagged = ds["n_flagged"].sel(ftype=list(frame.columns)).values
    rows = ['<tr class="total" data-bit="any"><td>any bit</td>'
            + "".join(_num(c, int(v)) for c, v in zip(frame.columns, flagged, strict=True))
            + "</tr>"]
    for name, row in frame.iterrows():
        rows.append(f'<tr data-bit="{html.escape(str(name))}"><td>{html.escape(str(name))}</td>'
                    + "".join(_num(c, int(v)) for c, v in row.items()) + "</tr>")
    return (f'<table class="mcal-table" id="flags-table"><caption>objects with each flag bit '
            f'set, of {total}; "object": input flags, "any": set on some metacal type'
            f'</caption><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>')


def duration(seconds: float | None) -> str:
    """Seconds as ``42 s``, ``3 min 5 s`` or ``2 h 10 min``."""
    if seconds is None or not math.isfinite(seconds):
        return "–"
    s = int(round(seconds))
    if s < 60:
        return f"{seconds:.1f} s" if seconds < 10 else f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {(s % 3600) // 60} min"


STATE_TEXT = {
    "empty": "no run yet (waiting for run.json)", "waiting": "planned, waiting for results",
    "running": "measuring", "done": "finished", "failed": "failed",
    "stopped": "stopped (its driver process is gone)",
}


def progress_html(view) -> str:
    """Progress of a run: state, parts, objects, rate, elapsed, ETA, Dask dashboard link.

    Parameters
    ----------
    view : RunView
    """
    items = [("state", STATE_TEXT.get(view.state, view.state))]
    if view.state != "empty":
        items += [
            ("parts", f"{view.parts_done} / {view.parts_total}"),
            ("objects", f"{view.objects_done} / {view.objects_total}"),
            ("objects/s", "–" if not view.rate else f"{view.rate:.4g}"),
            ("elapsed", duration(view.elapsed)),
            ("ETA", "done" if view.state == "done" else duration(view.eta)),
        ]
    cells = "".join(f'<div class="stat"><div class="label">{html.escape(k)}</div>'
                    f'<div class="value" data-field="{html.escape(k)}">{html.escape(v)}</div>'
                    f"</div>" for k, v in items)
    link = view.dask_dashboard
    if link:
        safe = html.escape(link)
        cells += (f'<div class="stat"><div class="label">Dask</div><div class="value">'
                  f'<a href="{safe}" target="_blank" data-field="dask">dashboard</a></div></div>')
    error = ""
    if view.progress is not None and view.progress.record.error:
        error = f'<p class="error">{html.escape(view.progress.record.error)}</p>'
    return f'<div class="stats state-{view.state}">{cells}</div>{error}'
