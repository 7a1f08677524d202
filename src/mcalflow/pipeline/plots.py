"""The run's figure: what a person looks at after `mcalflow run` (``DIR/summary.png``).

Three panels from the catalog and the reduced sums: the noshear S/N distribution,
the per-object response R11/R22, and the calibrated shear per cut with jackknife
errors (m and c per cut for paired simulations).
"""

from __future__ import annotations

import os
import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mcalflow.io.catalog import read_catalog  # noqa: E402
from mcalflow.stats.bias import paired_mc  # noqa: E402
from mcalflow.stats.sums import ShearSums  # noqa: E402

PLOT_COLUMNS = ["flags_noshear", "s2n_noshear", "e1_1p", "e1_1m", "e2_2p", "e2_2m"]


def plot_run(out: str, sums: ShearSums, shear=None, step: float = 0.01) -> str:
    """Write ``out/summary.png`` and return its path.

    Parameters
    ----------
    out : str
        Run directory (its ``catalog/`` is read for the distributions).
    sums : ShearSums
        Reduced sums of the run.
    shear : (float, float), optional
        True shear of the plus half for paired runs.
    step : float
        Metacal step (per-object R = (e+ - e-) / (2 step)).
    """
    cat = read_catalog(os.path.join(out, "catalog"), columns=PLOT_COLUMNS)
    col = {c: cat.column(c).to_numpy() for c in PLOT_COLUMNS}
    ok = (col["flags_noshear"] == 0) & np.isfinite(col["s2n_noshear"])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), width_ratios=(1, 1, 1.2))

    s2n = col["s2n_noshear"][ok & (col["s2n_noshear"] > 0)]
    if len(s2n):
        bins = np.logspace(np.log10(max(s2n.min(), 0.5)), np.log10(s2n.max() * 1.01), 40)
        axes[0].hist(s2n, bins=bins, histtype="step", lw=1.5)
        axes[0].set_xscale("log")
    axes[0].set(xlabel="S/N (noshear)", ylabel="objects",
                title=f"{ok.sum()} of {len(ok)} measured on noshear")

    r11 = (col["e1_1p"] - col["e1_1m"]) / (2 * step)
    r22 = (col["e2_2p"] - col["e2_2m"]) / (2 * step)
    fin = np.isfinite(r11) & np.isfinite(r22)
    if fin.any():
        lo, hi = np.percentile(np.concatenate([r11[fin], r22[fin]]), [1, 99])
        bins = np.linspace(lo, hi, 50)
        axes[1].hist(r11[fin], bins=bins, histtype="step", lw=1.5,
                     label=f"R11, mean {r11[fin].mean():.3f}")
        axes[1].hist(r22[fin], bins=bins, histtype="step", lw=1.5,
                     label=f"R22, mean {r22[fin].mean():.3f}")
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
    ax.set_yticks(y, [textwrap.fill(c, 22) for c in cuts], fontsize=7)
    ax.set_ylim(-0.6, len(cuts) - 0.4)
    ax.legend()
    fig.tight_layout()
    path = os.path.join(out, "summary.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
