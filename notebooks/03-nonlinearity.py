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
# # Weak-shear nonlinearity: B(gamma) = m + alpha gamma^2
#
# Metacalibration measures the *linear* response to shear. A shape estimator responds
# to a finite shear with higher orders too, so the bias depends on the shear itself:
#
#     <g_meas> = (1 + B(gamma)) gamma_true,      B(gamma) = m + alpha gamma^2
#
# (section 9 of Sheldon & Huff 2017: alpha ~ 1 for the toy model, ~0.6 for their image
# simulations). At cosmic-shear values (|gamma| ~ 0.02) `alpha gamma^2` is a few 1e-4;
# at cluster lensing shears (0.1) it is percent level.
#
# Two measurements of `B(gamma)` at gamma = 0.02 ... 0.10, each with a noise-cancelling
# design (every object with +g and -g, and rotated by 90 degrees), fitted with
# `mcalflow.stats.fit_nonlinear`:
#
# 1. the paper's **toy model** (`mcalflow.sims.toy`): analytic shapes, measured shape
#    `0.6 e' + n`, metacal by shearing `e'` again (no images);
# 2. **image simulations**: noiseless exponential galaxies under a Moffat PSF in rings
#    of four orientations, through the full image pipeline (`measure_batch`).
#
# **Size knob:** `MCALFLOW_NB_N` toy objects per shear and member (default 200 000;
# the image simulations use `N / 1000` galaxies per shear, at least 8).

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from mcalflow import MetacalConfig, measure_batch
from mcalflow.sims.toy import ToyConfig, toy_catalog
from mcalflow.stats import ShearSums, fit_nonlinear, paired_mc
from mcalflow.testing import exponential_batch

N = int(os.environ.get("MCALFLOW_NB_N", "200000"))
N_IMAGES = 4 * max(2, N // 4000)  # galaxies per shear in the image simulations
GAMMAS = np.array([0.02, 0.04, 0.06, 0.08, 0.10])
NPATCH = 20
print(f"toy model: {N} objects per shear and member; images: {N_IMAGES} galaxies per shear")

# %% [markdown]
# ## 1. The toy model
#
# `toy_catalog(seed, n, g, rotate=...)` is a catalog table of the toy model with the
# columns of a real run (`e1_1p`, `flags_2m`, ...). The `plus`/`minus` members share
# every draw but the sign of the shear; the rotated members negate the intrinsic shape.
# Patches (for jackknife errors) are the object ids modulo `NPATCH`, the same in every
# member, so each patch holds whole groups.

# %%
cfg = ToyConfig()  # sigma_e 0.2, response 0.6, noise 0.2, step 0.01


def toy_sums(g: float, n: int, seed: int = 9) -> ShearSums:
    """Paired sums of the toy model at shear (g, 0): +g/-g halves, rotated members added."""
    total = 0
    for sign, half in ((1, "plus"), (-1, "minus")):
        for rotate in (False, True):
            table = toy_catalog(seed, n, (sign * g, 0.0), cfg, rotate=rotate)
            ids = table.column("id").to_numpy()
            total = total + ShearSums.from_table(table, cuts=["flags == 0"], patch=ids % NPATCH,
                                                 step=cfg.step, half=half, npatch=NPATCH)
    return total


toy = [paired_mc(toy_sums(g, N), (g, 0.0)).iloc[0] for g in GAMMAS]
toy_m = np.array([r["m"] for r in toy])
toy_err = np.array([r["m_err"] for r in toy])
toy_fit = fit_nonlinear(GAMMAS, toy_m, toy_err)
print(f"toy model: m = {toy_fit.m:+.2e} +/- {toy_fit.m_err:.1e}, "
      f"alpha = {toy_fit.alpha:.3f} +/- {toy_fit.alpha_err:.3f} "
      f"(chi2 {toy_fit.chi2:.1f} for {toy_fit.dof} dof; paper: alpha ~ 1)")

# %% [markdown]
# ## 2. Image simulations
#
# Exponential galaxies (hlr 0.4-0.8", ellipticity up to 0.2) under a Moffat PSF, rings
# of four orientations (0, 45, 90, 135 degrees), sheared by +g and by -g, noiseless so
# that fixnoise is off; each ring is a jackknife patch. This is the full image path:
# PSF deconvolution, shear, reconvolution, adaptive moments on all five images.

# %%
noiseless = MetacalConfig(fixnoise=False)


def image_sums(g: float, n: int) -> ShearSums:
    """Paired sums of a noiseless ring simulation at shear (g, 0)."""
    total = 0
    for sign, half in ((1, "plus"), (-1, "minus")):
        batch = exponential_batch(n, (sign * g, 0.0), noise=0.0, seed=5)
        table = measure_batch(batch, noiseless)
        total = total + ShearSums.from_table(table, cuts=["flags == 0"],
                                             patch=np.arange(n) // 4, step=noiseless.step,
                                             half=half)
    return total


images = [paired_mc(image_sums(g, N_IMAGES), (g, 0.0)).iloc[0] for g in GAMMAS]
img_m = np.array([r["m"] for r in images])
img_err = np.maximum([r["m_err"] for r in images], 1e-6)  # noiseless: tiny scatter
img_fit = fit_nonlinear(GAMMAS, img_m, img_err)
print(f"image sims: m = {img_fit.m:+.2e} +/- {img_fit.m_err:.1e}, "
      f"alpha = {img_fit.alpha:.3f} +/- {img_fit.alpha_err:.3f} "
      f"(paper, its image simulations: alpha ~ 0.6)")

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True)
grid = np.linspace(0, GAMMAS.max() * 1.05, 100)
for ax, m, err, fit, title in ((axes[0], toy_m, toy_err, toy_fit, "toy model"),
                               (axes[1], img_m, img_err, img_fit, "noiseless image simulation")):
    ax.errorbar(GAMMAS, m, err, fmt="o", capsize=3, label="measured B(gamma)")
    ax.plot(grid, fit.m + fit.alpha * grid**2, "-",
            label=f"m + alpha g^2: alpha = {fit.alpha:.2f} +/- {fit.alpha_err:.2f}")
    ax.axhline(0, color="0.5", lw=0.8)
    ax.set_xlabel("true shear gamma")
    ax.set_title(title)
    ax.legend(fontsize=8)
axes[0].set_ylabel("multiplicative bias B(gamma)")
fig.tight_layout()

# %% [markdown]
# In both, `|m|` at small shear is far below 1e-3 and the bias grows as `gamma^2`. The
# toy model gives the paper's alpha ~ 1. For adaptive moments on these exponential
# galaxies alpha is also close to 1, where the paper quotes ~0.6 for its image
# simulations: alpha is a property of the estimator and of the galaxy population, so it
# is measured with simulations like the survey's. At the shear of a weak-lensing survey
# the nonlinearity is a few 1e-4; analyses of strong shears (cluster cores) must include
# it.
