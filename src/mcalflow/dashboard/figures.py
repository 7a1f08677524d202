"""Bokeh figures of the dashboard, each updated in place from new sums.

Every figure owns its ``ColumnDataSource``; :meth:`update` replaces the data, so a live
page changes without being redrawn from scratch.
"""

from __future__ import annotations

import numpy as np
from bokeh.models import (
    BasicTickFormatter,
    ColorBar,
    ColumnDataSource,
    HoverTool,
    LinearColorMapper,
)
from bokeh.palettes import RdBu11, Viridis256
from bokeh.plotting import figure

from mcalflow.dashboard.derived import SNPoint
from mcalflow.stats.report import RunReport

#: (quantity, axis label, log x) of the histogram figures
HISTOGRAMS = (("s2n", "S/N (noshear)", True), ("T_ratio", "T_ratio (noshear)", False),
              ("R", "response", False), ("mfrac", "masked fraction", False))
_COLORS = ("#1f77b4", "#d62728")


def _figure(title: str, **kw):
    fig = figure(title=title, height=kw.pop("height", 240), width=kw.pop("width", 330),
                 toolbar_location="above", tools="pan,wheel_zoom,box_zoom,reset,save", **kw)
    fig.toolbar.logo = None
    fig.toolbar.autohide = True
    fig.title.text_font_size = "10pt"
    return fig


def _empty_hist() -> dict:
    return {"left": [], "right": [], "top": []}


class Histograms:
    """S/N, T_ratio, R11/R22 and mfrac of the run's report."""

    def __init__(self):
        self.sources: dict[str, ColumnDataSource] = {}
        self.figures = []
        for q, label, log in HISTOGRAMS:
            fig = _figure(label, x_axis_type="log" if log else "linear")
            fig.xaxis.axis_label = label
            fig.yaxis.axis_label = "objects"
            names = ("R11", "R22") if q == "R" else (q,)
            for k, name in enumerate(names):
                src = ColumnDataSource(_empty_hist())
                legend = {"legend_label": name} if q == "R" else {}
                fig.quad(left="left", right="right", top="top", bottom=0, source=src,
                         fill_alpha=0.35, fill_color=_COLORS[k], line_color=_COLORS[k],
                         **legend)
                self.sources[name] = src
            if q == "R":
                fig.legend.location = "top_left"
                fig.legend.label_text_font_size = "8pt"
            self.figures.append(fig)

    def update(self, report: RunReport | None) -> None:
        """Show the histograms of ``report`` (empty when None)."""
        for name, src in self.sources.items():
            if report is None:
                src.data = _empty_hist()
                continue
            edges, counts = report.histogram(name)
            used = np.flatnonzero(counts)
            lo, hi = (used[0], used[-1] + 1) if len(used) else (0, 0)
            src.data = {"left": edges[lo:hi], "right": edges[lo + 1:hi + 1],
                        "top": counts[lo:hi]}
        if report is not None:
            for fig, (q, label, _) in zip(self.figures, HISTOGRAMS, strict=True):
                names = ("R11", "R22") if q == "R" else (q,)
                means = ", ".join(f"<{n}> = {report.mean(n):.3g}" for n in names)
                fig.title.text = f"{label}: {means}" if q != "s2n" else \
                    f"{label}: {report.count('s2n')} of {int(report.dataset['nobj'])} measured"


class PatchMap:
    """The jackknife patches on the sky (or on a grid), coloured by a per-patch value."""

    def __init__(self):
        self.source = ColumnDataSource({"x": [], "y": [], "patch": [], "N": [], "value": []})
        self.mapper = LinearColorMapper(palette=Viridis256, nan_color="#cccccc")
        fig = _figure("patches", width=440, height=380, match_aspect=True)
        fig.scatter("x", "y", source=self.source, size=18, line_color="#333333",
                    fill_color={"field": "value", "transform": self.mapper})
        fig.add_tools(HoverTool(tooltips=[("patch", "@patch"), ("N", "@N"),
                                          ("value", "@value{0.0000e}")]))
        fig.add_layout(ColorBar(color_mapper=self.mapper, orientation="horizontal", height=8,
                                formatter=BasicTickFormatter(power_limit_low=-2),
                                padding=4), "below")
        self.figure = fig

    def update(self, values: dict | None, centers: np.ndarray | None, quantity: str) -> None:
        """Draw ``values`` (:func:`mcalflow.dashboard.derived.patch_values`).

        Patches are placed at their sky centres (ra increasing to the left, as on the
        sky) when the run has them, else on a grid by patch number.
        """
        fig = self.figure
        if values is None:
            self.source.data = {"x": [], "y": [], "patch": [], "N": [], "value": []}
            return
        patch = np.asarray(values["patch"])
        if centers is not None and len(centers) == len(patch):
            x, y = centers[patch, 0], centers[patch, 1]
            fig.xaxis.axis_label, fig.yaxis.axis_label = "ra [deg]", "dec [deg]"
            fig.x_range.flipped = True
        else:
            ncol = max(1, int(np.ceil(np.sqrt(len(patch)))))
            x, y = patch % ncol, -(patch // ncol)
            fig.xaxis.axis_label = fig.yaxis.axis_label = "patch number (no sky centres)"
            fig.x_range.flipped = False
        value = np.asarray(values["value"], dtype=np.float64)
        self.source.data = {"x": x, "y": y, "patch": patch, "N": values["N"], "value": value}
        finite = value[np.isfinite(value)]
        if quantity == "N" or not len(finite):
            self.mapper.palette = Viridis256
            lo, hi = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
        else:  # diverging around the value with every patch
            self.mapper.palette = list(reversed(RdBu11))
            half = float(np.max(np.abs(finite - values["total"]))) or 1e-12
            lo, hi = values["total"] - half, values["total"] + half
        self.mapper.low, self.mapper.high = lo, hi if hi > lo else lo + 1.0
        fig.title.text = f"patches coloured by {quantity}" + (
            "" if quantity == "N" else f" (all patches: {values['total']:.4g})")


class MvsSN:
    """m against the S/N threshold, with and without the selection response."""

    def __init__(self):
        fig = _figure("m of the cuts s2n > X (& the same rest)", width=400,
                      height=340)
        fig.xaxis.axis_label = "S/N threshold"
        fig.yaxis.axis_label = "m"
        fig.line(x=[0, 1], y=[0, 0], color="black", line_width=0.8, name="zero")
        self.sources = {}
        for k, (corr, label) in enumerate(((True, "R_S applied"), (False, "no R_S"))):
            src = ColumnDataSource({"x": [], "m": [], "lo": [], "hi": [], "cut": []})
            fig.segment(x0="x", y0="lo", x1="x", y1="hi", source=src, color=_COLORS[k])
            fig.scatter("x", "m", source=src, size=8, color=_COLORS[k], legend_label=label)
            self.sources[corr] = src
        fig.add_tools(HoverTool(tooltips=[("cut", "@cut"), ("m", "@m{0.0000e}")]))
        fig.legend.location = "top_right"
        self.figure = fig

    def update(self, points: list[SNPoint]) -> None:
        """Draw the points of :func:`mcalflow.dashboard.derived.sn_points`."""
        xs = []
        for corr, src in self.sources.items():
            sel = [p for p in points if p.corrected == corr]
            x = [p.threshold + (0.15 if corr else -0.15) for p in sel]
            xs += x
            src.data = {"x": x, "m": [p.m for p in sel], "lo": [p.m - p.m_err for p in sel],
                        "hi": [p.m + p.m_err for p in sel], "cut": [p.cut for p in sel]}
        if points:
            rest = points[0].rest
            self.figure.title.text = f"cuts s2n > X & {rest}" if rest else "cuts s2n > X"
        zero = self.figure.select_one({"name": "zero"})
        if xs and zero is not None:
            zero.data_source.data = {"x": [min(xs) - 1, max(xs) + 1], "y": [0, 0]}
