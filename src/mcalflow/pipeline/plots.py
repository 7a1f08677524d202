"""The run's figure: what a person looks at after `mcalflow run` (``DIR/summary.png``).

Three panels from the reduced sums only (never catalog rows): the noshear S/N
distribution, the per-object response R11/R22 (histograms of the run's
:class:`~mcalflow.stats.report.RunReport`), and the calibrated shear per cut with
jackknife errors (m and c per cut for paired simulations).
"""

from __future__ import annotations

import os
import textwrap

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import LogLocator, MaxNLocator, NullFormatter, StrMethodFormatter

from mcalflow.stats.bias import paired_mc
from mcalflow.stats.report import RunReport
from mcalflow.stats.sums import ShearSums


def plot_run(out: str, sums: ShearSums, report: RunReport, shear=None) -> str:
    """Write ``out/summary.png`` and return its path.

    Parameters
    ----------
    out : str
        Run directory.
    sums : ShearSums
        Reduced sums of the run.
    report : RunReport
        Reduced counts and histograms of the run.
    shear : (float, float), optional
        True shear of the plus half for paired runs.
    """
    # a Figure of its own, not pyplot: the process's backend (a notebook's inline one,
    # say) is left alone, and nothing is registered with pyplot's figure manager
    fig = Figure(figsize=(15, 4.2))
    # fixed margins, room on the left of the third panel for the cuts (wrapped at 22
    # characters): a layout engine ("tight") measures every text with an extra draw
    # (the figure took 0.5 s with it, 0.27 s without)
    axes = fig.subplots(1, 3, width_ratios=(1, 1, 1.2),
                        gridspec_kw=dict(left=0.06, right=0.99, bottom=0.12, top=0.92,
                                         wspace=0.36))

    edges, counts = report.histogram("s2n")
    if counts.any():
        axes[0].stairs(counts, edges, lw=1.5)
        axes[0].set_xscale("log")
        # plain labels (10, 100, ...) and unlabelled minor ticks at 2 and 5: the log
        # axis's default 10^k labels go through mathtext's parser (0.15 s on a process's
        # first figure) and its 8 minor ticks per decade through 0.1 s more of tick set-up
        axes[0].xaxis.set_major_formatter(StrMethodFormatter("{x:g}"))
        axes[0].xaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
        axes[0].xaxis.set_minor_formatter(NullFormatter())
        used = np.flatnonzero(counts)  # the fixed bins span 0.1-1e4: show the occupied ones
        axes[0].set_xlim(edges[used[0]], edges[used[-1] + 1])
    total = int(report.dataset["nobj"])
    axes[0].set(xlabel="S/N (noshear)", ylabel="objects",
                title=f"{report.count('s2n')} of {total} measured on noshear")

    if report.count("R11"):
        for q in ("R11", "R22"):
            edges, counts = report.histogram(q)
            axes[1].stairs(counts, edges, lw=1.5, label=f"{q}, mean {report.mean(q):.3f}")
        axes[1].legend()
    axes[1].set(xlabel="per-object response", ylabel="objects", title="shear response")

    cuts = [str(c) for c in sums.cuts]
    y = np.arange(len(cuts))
    ax = axes[2]
    if sums.has_half:
        for k, corr in enumerate((True, False)):
            mc = paired_mc(sums, shear, correct_selection=corr)
            ax.errorbar(mc["m"].to_numpy(), y + 0.15 * (k - 0.5), xerr=mc["m_err"].to_numpy(),
                        fmt="o", label="m, R_S applied" if corr else "m, no R_S")
        ax.axvline(0, color="k", lw=0.8)
        ax.set(xlabel="m (paired +/-g)", title=f"multiplicative bias, g_true = {tuple(shear)}")
    else:
        est = sums.estimate()
        for k, comp in enumerate(("g1", "g2")):
            ax.errorbar(est[comp].to_numpy(), y + 0.15 * (k - 0.5),
                        xerr=est[f"{comp}_err"].to_numpy(), fmt="o", label=comp)
        ax.axvline(0, color="k", lw=0.8)
        ax.set(xlabel="calibrated shear (jackknife errors)", title="shear per cut")
    # at most 5 intervals: the default's ~9 ticks of 0.0025 overlapped in this panel
    ax.xaxis.set_major_locator(MaxNLocator(nbins=5))
    ax.set_yticks(y, [textwrap.fill(c, 22) for c in cuts], fontsize=7)
    ax.set_ylim(-0.6, len(cuts) - 0.4)
    ax.legend()
    path = os.path.join(out, "summary.png")
    fig.savefig(path, dpi=100)
    return path
