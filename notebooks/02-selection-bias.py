# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Selection bias and its correction: the paper's section 3 and Table 3
#
# A cut on a measured quantity (here the S/N) correlates with the shear: sheared
# galaxies are measured a little brighter or fainter depending on their orientation, so
# which objects pass the cut depends on the shear. Metacalibration measures this from
# the data as well: the cut is re-evaluated on the quantities of each sheared image,
#
#     <R_S>_ij = (<e_i>^{S_jp} - <e_i>^{S_jm}) / (2 step)
#     <gamma>  = (<R_gamma> + <R_S>)^{-1} <e>^S
#
# Without `R_S`, `m` drifts with the S/N threshold (the paper: +15.6e-3 at S/N > 7 to
# -8.3e-3 at S/N > 19, Table 3); with it, `m` is consistent with zero at every cut.
#
# Here: a paired BDK simulation (`mcalflow sim bdk --paired --negate-noise`: every galaxy
# with +g and -g, each also with its noise negated, which cancels shape and noise to
# first order) measured by `mcalflow run` with several S/N cuts, and `m` against the cut
# with and without `R_S`, from the run's mergeable sums.
#
# **Size knob:** `MCALFLOW_NB_N` galaxies (default 2000: a few minutes on two cores;
# errors on m of ~1.5e-2, so the trend is barely visible: the paper's precision needs
# ~1e6 galaxies, a cluster run of the same two commands, see `04-survey-run` and
# `deploy/`). `MCALFLOW_NB_WORKERS` processes (default 2). Needs the shared simulation
# data (`$MCALFLOW_SHARED_DATA`, default `../shared/data`).

# %%
import os
import shlex
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import display

from mcalflow.cli import main as mcalflow_main
from mcalflow.sims.cosmos import SizeFluxKDE
from mcalflow.stats import ShearSums, paired_mc

N = int(os.environ.get("MCALFLOW_NB_N", "2000"))
WORKERS = int(os.environ.get("MCALFLOW_NB_WORKERS", "2"))
WORK = Path(os.environ.get("MCALFLOW_NB_WORK", "work")) / "02-selection-bias"
SHEAR = (0.02, 0.0)
THRESHOLDS = (7, 10, 13, 15, 17, 19)
CUTS = [f"s2n > {t} & flags == 0" for t in THRESHOLDS]

SizeFluxKDE.cosmos()  # the shared COSMOS fits: a clear error here if they are absent
print(f"{N} galaxies x 4 members, {WORKERS} workers, outputs in {WORK}")


def mcalflow(*args: str) -> None:
    """Run an ``mcalflow`` command line in this kernel (what the shell would run)."""
    print("$ mcalflow", shlex.join(args), flush=True)
    status = mcalflow_main(list(args))
    if status:
        raise RuntimeError(f"mcalflow {args[0]} exited with status {status}")


# %% [markdown]
# ## Simulate: paired +g/-g BDK galaxies with negated-noise partners
#
# Bulge + disk + knots galaxies with COSMOS sizes and fluxes under a Moffat PSF
# (paper section 5.1), written as MEDS files `plus`, `minus`, `plus_neg`, `minus_neg`
# with a truth table and `sim.json` (see `docs/sims.md`).

# %%
mcalflow("sim", "bdk", "--n", str(N), "--shear", *map(str, SHEAR), "--paired",
         "--negate-noise", "--seed", "1", "--out", str(WORK / "sim"), "--overwrite",
         "--quiet", "--workers", str(WORKERS))

# %% [markdown]
# ## Measure: `mcalflow run` with one cut per S/N threshold
#
# A simulation directory is measured as its design: the `plus` and `minus` halves are
# kept apart in the sums. Every cut is evaluated with each metacal type's own
# quantities (`s2n` means `s2n_1p` for the `1p` selection), which is what gives `R_S`.

# %%
cut_args = [arg for cut in CUTS for arg in ("--cut", cut)]
mcalflow("run", str(WORK / "sim"), "--paired", "--out", str(WORK / "run"), "--workers",
         str(WORKERS), "--npatch", "50", "--overwrite", "--no-progress", *cut_args)

# %% [markdown]
# ## m and c from the sums, with and without the selection response
#
# `sums.nc` holds plain sums over patches, cuts, types and the two halves; every number
# below is a function of these sums alone (errors: jackknife over the 50 patches,
# each holding whole galaxies with all their members).

# %%
sums = ShearSums.open(WORK / "run" / "sums.nc")
corrected = paired_mc(sums, SHEAR, correct_selection=True)
uncorrected = paired_mc(sums, SHEAR, correct_selection=False)
plus = ShearSums(sums.dataset.sel(half="plus", drop=True)).estimate()
table = plus[["N", "R11", "RS11"]].copy()
table["m (R + R_S)"] = corrected["m"]
table["m (R only)"] = uncorrected["m"]
table["m err"] = corrected["m_err"]
table["c1"] = corrected["c1"]
table.index = [f"S/N > {t}" for t in THRESHOLDS]
display(table)

# %% [markdown]
# ## m against the S/N cut (the paper's Table 3 as a figure)
#
# The band is the target, |m| < 1e-3. The paper's uncorrected values at the two ends of
# its range are marked; `docs/validation.md` has the same measurement on 60 000 pairs.

# %%
fig, ax = plt.subplots(figsize=(7, 4.5))
x = np.array(THRESHOLDS, dtype=float)
ax.axhspan(-1e-3, 1e-3, color="0.85", label="|m| < 1e-3")
ax.axhline(0, color="0.5", lw=0.8)
ax.errorbar(x - 0.15, uncorrected["m"], uncorrected["m_err"], fmt="s", color="C3",
            capsize=3, label="R only (no selection correction)")
ax.errorbar(x + 0.15, corrected["m"], corrected["m_err"], fmt="o", color="C0",
            capsize=3, label="R + R_S")
ax.plot([7, 19], [15.6e-3, -8.3e-3], "x", color="k", ms=9, mew=2,
        label="paper, no correction (Table 3)")
ax.set_xlabel("S/N threshold")
ax.set_ylabel("m")
ax.set_title(f"multiplicative bias, paired BDK simulation ({N} galaxies)")
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# With `R_S` every cut is consistent with zero; without it, `m` follows the threshold.
# At this size the error bars are wide: `sigma_m` falls as `1/sqrt(N)` (~3.8e-3 at
# 60 000 pairs for S/N > 10), so a part in a thousand needs a few million galaxies.
