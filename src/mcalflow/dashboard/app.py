"""The dashboard page (Panel): progress, shear per cut, m and c, histograms, flags, patches.

:class:`Dashboard` holds what all sessions share (the run's :class:`RunWatcher` and the
:class:`CutStore`); :meth:`Dashboard.page` builds one browser session's page, which polls
the watcher every ``refresh_ms`` and redraws only when the run's files or the added cuts
changed. Everything shown comes from sums (:mod:`mcalflow.dashboard.data`).
"""

from __future__ import annotations

import html
import os
import time

import panel as pn

from mcalflow.dashboard.cuts import ClientProvider, CutStore
from mcalflow.dashboard.data import RunView, RunWatcher
from mcalflow.dashboard.derived import (
    patch_quantities,
    patch_values,
    scan_cuts,
    sn_points,
    sn_series,
)
from mcalflow.dashboard.figures import Histograms, MvsSN, PatchMap
from mcalflow.dashboard.tables import (
    CutRows,
    cut_rows,
    cuts_table,
    flags_table,
    mc_table,
    progress_html,
)
from mcalflow.errors import CutError

CSS = """
:host { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; font-size: 13px; }
.mcal-table { border-collapse: collapse; margin: 4px 0 10px 0; }
.mcal-table caption { caption-side: top; text-align: left; color: #555; padding: 2px 0; }
.mcal-table th, .mcal-table td { border-bottom: 1px solid #e3e3e3; padding: 3px 9px; }
.mcal-table th { background: #f3f5f8; font-weight: 600; text-align: center; }
.mcal-table td.num { text-align: right; font-variant-numeric: tabular-nums;
  white-space: nowrap; }
.mcal-table td.cut { font-family: ui-monospace, monospace; white-space: nowrap; }
.mcal-table tr.total td { font-weight: 600; }
.mcal-table tr.pending td { color: #666; font-style: italic; }
.err { color: #777; font-size: 11px; }
.badge { font-family: system-ui, sans-serif; font-size: 10px; padding: 1px 5px;
  border-radius: 8px; margin-left: 6px; color: white; }
.badge-added { background: #2a7ab0; } .badge-saved { background: #2f8f4e; }
.stats { display: flex; flex-wrap: wrap; gap: 8px; }
.stat { background: #f3f5f8; border-radius: 6px; padding: 5px 12px; min-width: 90px; }
.stat .label { color: #666; font-size: 11px; }
.stat .value { font-size: 16px; font-weight: 600; }
.state-running .stat:first-child { background: #e4f1fb; }
.state-done .stat:first-child { background: #e4f6ea; }
.state-failed .stat:first-child, .state-stopped .stat:first-child { background: #fbe7e7; }
.error { color: #b00020; font-weight: 600; }
.info { color: #2f6f2f; }
.note { color: #666; }
.spinner { display: inline-block; width: 10px; height: 10px; border: 2px solid #2a7ab0;
  border-right-color: transparent; border-radius: 50%; animation: spin 0.8s linear infinite; }
@keyframes spin { to { transform: rotate(360deg); } }
h2 { font-size: 15px; margin: 10px 0 4px 0; }
"""


def _html(text: str = "", **kw) -> pn.pane.HTML:
    return pn.pane.HTML(text, stylesheets=[CSS], **kw)


class Dashboard:
    """The dashboard of one run directory, shared by every browser session.

    Parameters
    ----------
    out : str
        Run directory.
    provider : ClientProvider, optional
        Where added cuts are computed (default: a LocalCluster started on first use).
    refresh_ms : int
        How often each page polls the run directory.
    """

    def __init__(self, out: str, provider: ClientProvider | None = None,
                 refresh_ms: int = 1000):
        self.out = out
        self.provider = provider or ClientProvider()
        self.watcher = RunWatcher(out)
        self.cuts = CutStore(out, self.provider)
        self.refresh_ms = int(refresh_ms)

    def page(self) -> pn.viewable.Viewable:
        """A new session's page."""
        return Page(self).layout

    def close(self) -> None:
        """Stop the cut thread and a cluster started for cuts."""
        self.cuts.close()
        self.provider.close()


class Page:
    """One browser session's widgets, refreshed from the shared :class:`Dashboard`."""

    def __init__(self, app: Dashboard):
        self.app = app
        self._seen: tuple | None = None
        self.header = _html(sizing_mode="stretch_width")
        self.bar = pn.indicators.Progress(value=0, max=1, width=600, height=14)
        self.progress = _html(sizing_mode="stretch_width")
        self.cut_input = pn.widgets.TextInput(
            name="new cut (same syntax as --cut)", width=420,
            placeholder="s2n > 15 & T_ratio > 1.2 & flags == 0")
        self.add_button = pn.widgets.Button(name="Add cut", button_type="primary", width=90,
                                            align="end")
        self.save_button = pn.widgets.Button(name="Save cuts", width=100, align="end")
        self.scan_button = pn.widgets.Button(name="S/N scan (7-19)", width=130, align="end",
                                             visible=False)
        self.message = _html(sizing_mode="stretch_width", css_classes=["cut-message"])
        self.cuts_table = _html(sizing_mode="stretch_width")
        self.mc_table = _html(sizing_mode="stretch_width")
        self.flags = _html(sizing_mode="stretch_width")
        self.hists = Histograms()
        self.patch_map = PatchMap()
        self.mvsn = MvsSN()
        self.patch_cut = pn.widgets.Select(name="cut", width=260)
        self.patch_quantity = pn.widgets.Select(name="colour by", width=180,
                                                options=patch_quantities(False))
        self.cut_input.param.watch(self._on_add, "enter_pressed")
        self.add_button.on_click(self._on_add)
        self.save_button.on_click(self._on_save)
        self.scan_button.on_click(self._on_scan)
        self.patch_cut.param.watch(self._on_patch_choice, "value")
        self.patch_quantity.param.watch(self._on_patch_choice, "value")
        self.mc_section = pn.Column(_html("<h2>Multiplicative and additive bias</h2>"),
                                    self.mc_table, visible=False)
        self.mvsn_section = pn.Column(_html("<h2>m against the S/N threshold</h2>"),
                                      pn.pane.Bokeh(self.mvsn.figure), visible=False)
        self.layout = pn.Column(
            self.header, self.bar, self.progress,
            _html("<h2>Shear per cut</h2>"),
            pn.Row(self.cut_input, self.add_button, self.save_button, self.scan_button),
            self.message, self.cuts_table, self.mc_section,
            pn.Row(pn.Column(_html("<h2>Jackknife patches</h2>"),
                             pn.Row(self.patch_cut, self.patch_quantity),
                             pn.pane.Bokeh(self.patch_map.figure)),
                   self.mvsn_section,
                   pn.Column(_html("<h2>Flag counts</h2>"), self.flags)),
            _html("<h2>Distributions (from the run's report)</h2>"),
            pn.Row(*[pn.pane.Bokeh(f) for f in self.hists.figures]),
            sizing_mode="stretch_width", margin=(0, 16),
        )
        self.view: RunView | None = None
        self._groups: list[CutRows] = []
        self._doc = pn.state.curdoc
        self.refresh()
        pn.state.add_periodic_callback(self.refresh, period=app.refresh_ms)

    # --- refreshing ---------------------------------------------------------------
    def refresh(self) -> None:
        """Poll the run directory and the added cuts; redraw what changed."""
        try:
            view = self.app.watcher.current()
            self.app.cuts.poll(view.state == "done")
            self.view = view
            self._show_progress(view)
            entries = self.app.cuts.entries()
            ticking = int(time.monotonic()) if any(e.state == "running" for e in entries) else 0
            key = (view.version, view.state, self.app.cuts.version, ticking)
            if key != self._seen:
                self._seen = key
                self._show_results(view)
        except Exception as err:  # noqa: BLE001 - keep the page alive, say what broke
            self.message.object = f'<p class="error">dashboard error: {html.escape(str(err))}</p>'

    def _show_progress(self, view: RunView) -> None:
        run = view.run or {}
        inputs = run.get("inputs") or []
        desc = html.escape(str(run.get("patches") or ""))
        self.header.object = (
            f'<h1 style="font-size:20px;margin:8px 0 2px 0">mcalflow calibration dashboard</h1>'
            f'<div class="note">run directory <code>{html.escape(os.path.abspath(view.out))}'
            f"</code> · {len(inputs)} input{'s' if len(inputs) != 1 else ''} · "
            f"jackknife: {desc}</div>")
        self.bar.max = max(1, view.parts_total)
        self.bar.value = min(view.parts_done, self.bar.max)
        self.progress.object = progress_html(view)

    def _show_results(self, view: RunView) -> None:
        entries = self.app.cuts.entries()
        groups = []
        if view.sums is not None:
            groups.append(cut_rows(view.sums, view.shear, "run"))
        pending = []
        for e in entries:
            if e.sums is not None and view.sums is not None:
                groups.append(cut_rows(e.sums, view.shear, "saved" if e.saved else "added"))
            elif e.state != "done":
                pending.append((e.cut, e.status()))
        self._groups = groups
        if view.sums is None:
            self.cuts_table.object = '<p class="note">no sums yet</p>' + (
                cuts_table([], pending) if pending else "")
        else:
            self.cuts_table.object = cuts_table(groups, pending)
        paired = view.paired
        self.mc_section.visible = self.mvsn_section.visible = paired
        self.scan_button.visible = paired
        if paired:
            self.mc_table.object = mc_table(groups, view.shear)
            sets = [view.sums] + [e.sums for e in entries if e.sums is not None]
            self.mvsn.update(sn_series(sn_points(sets, view.shear)))
        self.flags.object = flags_table(view.report) if view.sums is not None else ""
        self.hists.update(view.report)
        self._update_patch_choices(view, entries)
        self._draw_patches()

    def _update_patch_choices(self, view: RunView, entries) -> None:
        labels = list(view.sums.cuts) if view.sums is not None else []
        labels += [e.cut for e in entries if e.sums is not None]
        if self.patch_cut.options != labels:
            value = self.patch_cut.value if self.patch_cut.value in labels else None
            self.patch_cut.options = labels
            self.patch_cut.value = value or (labels[-1] if labels else None)
        quantities = patch_quantities(view.paired)
        if self.patch_quantity.options != quantities:
            self.patch_quantity.options = quantities
            if self.patch_quantity.value not in quantities:
                self.patch_quantity.value = quantities[0]

    def _draw_patches(self) -> None:
        view, cut, quantity = self.view, self.patch_cut.value, self.patch_quantity.value
        if view is None or view.sums is None or not cut or not quantity:
            self.patch_map.update(None, None, quantity or "N")
            return
        sums = view.sums if cut in view.sums.cuts else next(
            (e.sums for e in self.app.cuts.entries() if e.cut == cut and e.sums is not None),
            None)
        if sums is None:
            return
        self.patch_map.update(patch_values(sums, cut, quantity, view.shear), view.centers,
                              quantity)

    # --- events -----------------------------------------------------------------------
    def _soon(self, callback=None) -> None:
        """Run ``callback`` (default: a refresh) on the session's next tick, with its
        document locked: a widget event such as Enter in a text box may run without the
        lock, and changing a figure needs it."""
        callback = callback or self.refresh
        doc = self._doc
        if doc is not None and doc.session_context is not None:
            doc.add_next_tick_callback(callback)
        else:
            callback()

    def _on_patch_choice(self, _event) -> None:
        self._soon(self._draw_patches)

    def _taken(self) -> list[str]:
        view = self.view
        return list(view.sums.cuts) if view is not None and view.sums is not None else []

    def _on_add(self, _event) -> None:
        expr = self.cut_input.value_input or self.cut_input.value or ""
        try:
            labels = self.app.cuts.check(expr, self._taken())
        except CutError as err:
            self.message.object = f'<p class="error" id="cut-error">{html.escape(str(err))}</p>'
            return
        done = self.view is not None and self.view.state == "done"
        self.app.cuts.add(labels, run_done=done)
        self.message.object = (f'<p class="info">added <code>{html.escape(labels[0])}</code>'
                               + (": computed over the catalog parts on Dask (its row shows "
                                  "the progress)" if done else
                                  ": computed when the run has finished") + "</p>")
        self.cut_input.value = ""
        self.cut_input.value_input = ""
        self._soon()

    def _on_scan(self, _event) -> None:
        taken = set(self._taken()) | {e.cut for e in self.app.cuts.entries()}
        new = [c for c in scan_cuts() if c not in taken]
        if not new:
            self.message.object = '<p class="info">the S/N scan cuts are all shown</p>'
            return
        self.app.cuts.add(new, run_done=self.view is not None and self.view.state == "done")
        self.message.object = (f'<p class="info">S/N scan: {len(new)} cuts '
                               f"<code>s2n &gt; 7 … 19 &amp; flags == 0</code> added</p>")
        self._soon()

    def _on_save(self, _event) -> None:
        try:
            path = self.app.cuts.save()
        except (OSError, ValueError) as err:
            self.message.object = f'<p class="error">cannot save: {html.escape(str(err))}</p>'
            return
        n = len(self.app.cuts.entries())
        self.message.object = (f'<p class="info" id="cut-saved">saved {n} cut'
                               f"{'s' if n != 1 else ''} to <code>{html.escape(path)}</code> "
                               f"(<code>mcalflow summarize</code> includes them)</p>")
        self._soon()
