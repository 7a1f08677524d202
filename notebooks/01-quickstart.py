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
# # mcalflow quickstart: arrays in, a metacal catalog out
#
# Metacalibration (Sheldon & Huff 2017, arXiv:1702.02601) measures the response of a
# shape estimator to shear from the data themselves: every image is deconvolved by its
# PSF, sheared by a small `+/- step`, and reconvolved by a round kernel slightly larger
# than the PSF. The shape measured on the five images `noshear, 1p, 1m, 2p, 2m` gives
# `R = (e^+ - e^-) / (2 step)`, which calibrates the shear.
#
# This notebook: simulated galaxies as numpy arrays, `measure_batch`, the catalog; the
# five metacal images of one galaxy and their PSFs; R from one object; what fixnoise does
# to the noise. Open it with Jupyter's jupytext support, or
# `jupytext --to ipynb notebooks/01-quickstart.py`.
#
# **Size knob:** `MCALFLOW_NB_N` galaxies (default 200, a few seconds).

# %%
import os

import galsim
import matplotlib.pyplot as plt
import numpy as np

from mcalflow import MetacalConfig, StampBatch, measure_batch
from mcalflow.flags import flagstr
from mcalflow.metacal import get_metacal
from mcalflow.stats import ShearSums
from mcalflow.testing import PIXEL_SCALE, exponential_batch

N = int(os.environ.get("MCALFLOW_NB_N", "200"))
N = 4 * max(1, N // 4)  # rings of four orientations
SHEAR = (0.02, 0.0)
print(f"{N} galaxies, true shear {SHEAR}")

# %% [markdown]
# ## Arrays in
#
# `mcalflow.testing.exponential_batch` (the galaxies of `mcalflow demo`) draws exponential
# galaxies of half-light radius 0.4-0.8" under a Moffat PSF (FWHM 0.9", g2 = 0.025) on
# 48x48 stamps of 0.263"/pixel, in rings of four orientations. Any stack of cutouts
# works the same way: `StampBatch.from_arrays(image, weight, psf)` with `image` and
# `weight` of shape `(N, ny, nx)` and `psf` of `(N, py, px)` (or one PSF for all),
# plus optional Jacobians, centres, masks, ids and positions.

# %%
noise = 0.02
sim = exponential_batch(N, SHEAR, noise=noise, seed=1)
batch = StampBatch.from_arrays(sim.image, sim.weight, sim.psf, row0=sim.row0, col0=sim.col0,
                               ids=sim.ids)
print(f"{len(batch)} stamps of {batch.stamp_shape}, PSF stamps {batch.psf.shape[1:]}")

# %% [markdown]
# ## `measure_batch`: the catalog
#
# One call runs metacal and the estimator (adaptive moments, `am`, by default) on every
# type; the result is a `pyarrow.Table` with one row per input object, in input order.
# Failures are flagged rows, never missing rows. Columns and units are documented in
# `mcalflow.schema`.

# %%
config = MetacalConfig(seed=7)  # kernel fitgauss, estimator am, step 0.01, fixnoise on
table = measure_batch(batch, config)
catalog = table.to_pandas()
print(f"{table.num_rows} rows, {table.num_columns} columns")
catalog[["id", "flags", "psf_T", "e1_noshear", "e2_noshear", "T_ratio_noshear",
         "s2n_noshear", "e1_1p", "e1_1m"]].head()

# %%
bad = catalog[catalog["flags"] != 0]
print(f"{len(bad)} flagged objects", *(f"id {r.id}: {flagstr(r.flags)}" for r in bad.itertuples()))

# %% [markdown]
# ## The five metacal images of one galaxy, and their PSFs
#
# `get_metacal` is the image half of `measure_batch`: a batch in, the images of every
# type out. The PSF of every metacal image is the round reconvolution kernel (here
# `fitgauss`: a round Gaussian a little larger than the PSF, dilated by `1 + 2 step`).
# The shears are 1% and invisible by eye; the differences `1p - noshear` show them.

# %%
one = StampBatch.from_arrays(sim.image[:1], sim.weight[:1], sim.psf[:1], row0=sim.row0[:1],
                             col0=sim.col0[:1], ids=sim.ids[:1])
mcal = get_metacal(one, MetacalConfig(fixnoise=False))
kernel_sigma = float(mcal.kernels.sigma[0])  # arcsec
kernel = galsim.Gaussian(sigma=kernel_sigma).drawImage(
    nx=one.psf.shape[2], ny=one.psf.shape[1], scale=PIXEL_SCALE).array

fig, axes = plt.subplots(2, 6, figsize=(15, 6))
axes[0, 0].imshow(one.image[0], origin="lower", cmap="gray_r")
axes[0, 0].set_title("original")
for ax, t in zip(axes[0, 1:], mcal.types, strict=True):
    ax.imshow(mcal.image(t)[0], origin="lower", cmap="gray_r")
    ax.set_title(t)
axes[1, 0].imshow(one.psf[0], origin="lower", cmap="gray_r")
axes[1, 0].set_title("PSF (Moffat)")
axes[1, 1].imshow(kernel, origin="lower", cmap="gray_r")
axes[1, 1].set_title(f"kernel, sigma {kernel_sigma:.3f}\"")
for ax, t in zip(axes[1, 2:], ("1p", "1m", "2p", "2m"), strict=True):
    diff = mcal.image(t)[0] - mcal.image("noshear")[0]
    lim = np.abs(diff).max()
    ax.imshow(diff, origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax.set_title(f"{t} - noshear")
for ax in axes.flat:
    ax.set_xticks([])
    ax.set_yticks([])
fig.suptitle("metacal images of one galaxy (top) and their PSFs and shear differences (bottom)")
fig.tight_layout()

# %% [markdown]
# ## R from one object
#
# `R_ij = (e_i^{jp} - e_i^{jm}) / (2 step)`, from the catalog columns of one row. For
# adaptive moments (no PSF correction, distortion-style `e`) R is about twice that of a
# reduced-shear estimator, and below it for small galaxies: the PSF dilutes the shape.

# %%
row = catalog.iloc[0]
step = config.step
R = np.array([[(row[f"e{i}_{j}p"] - row[f"e{i}_{j}m"]) / (2 * step) for j in (1, 2)]
              for i in (1, 2)])
print(f"object {int(row['id'])}: T_ratio {row['T_ratio_noshear']:.2f}, R =\n{R.round(4)}")

# %% [markdown]
# Averaged over the sample, the responses calibrate the mean shape into the shear.
# `ShearSums` holds the plain sums behind every estimate (mergeable with `+`), with a
# jackknife over patches (here, one patch per ring of four):

# %%
sums = ShearSums.from_table(table, cuts=["flags == 0", "s2n > 10 & flags == 0"],
                            patch=np.arange(len(batch)) // 4, step=step)
est = sums.estimate()
est[["N", "R11", "R22", "RS11", "g1", "g1_err", "g2", "g2_err"]]

# %%
print(f"true g1 = {SHEAR[0]}; measured g1 = {est['g1'].iloc[0]:.4f} "
      f"+/- {est['g1_err'].iloc[0]:.4f} (flags == 0)")

# %% [markdown]
# ## fixnoise: the noise is sheared too
#
# Deconvolving, shearing and reconvolving a noisy image shears its noise: the noise of
# the `1p` image is correlated along one axis, that of `1m` along the other, and a shape
# estimator responds to that as if it were shear (a spurious response, biasing R).
# fixnoise (paper section 4.1) adds a second noise field, rotated by 90 degrees, run
# through the same operations and rotated back: it is sheared the *opposite* way, and
# the anisotropy cancels. The price is twice the noise variance (the weight is halved).
#
# Below: pure-noise stamps through metacal, and the autocorrelation of the noise of
# `1p` minus that of `1m` (the same noise in both, so only the shear differs). Its
# quadrupole moment `e1` is the anisotropy that becomes a spurious response.

# %%
n_noise = max(64, N)
rng = np.random.default_rng(3)
pure = rng.normal(0.0, 1.0, (n_noise, 48, 48))
noise_batch = StampBatch.from_arrays(pure, np.ones_like(pure), sim.psf[0])


def autocorrelation(images: np.ndarray) -> np.ndarray:
    """Mean autocorrelation of a stack of images, zero lag in the centre."""
    power = np.abs(np.fft.fft2(images)) ** 2
    return np.fft.fftshift(np.fft.ifft2(power).real, axes=(-2, -1)).mean(axis=0)


def quadrupole_e1(diff: np.ndarray, acf: np.ndarray, radius: float = 6.0) -> float:
    """``sum diff (x^2 - y^2) / sum acf r^2`` within ``radius`` pixels of zero lag."""
    c = acf.shape[0] // 2
    y, x = np.mgrid[-c:c, -c:c]
    inside = x**2 + y**2 <= radius**2
    return float((diff * (x**2 - y**2))[inside].sum() / (acf * (x**2 + y**2))[inside].sum())


fig, axes = plt.subplots(1, 2, figsize=(9, 4))
for ax, fix in zip(axes, (False, True), strict=True):
    noise_mcal = get_metacal(noise_batch, MetacalConfig(fixnoise=fix, seed=11))
    acf = autocorrelation(noise_mcal.image("noshear"))
    diff = autocorrelation(noise_mcal.image("1p")) - autocorrelation(noise_mcal.image("1m"))
    c = diff.shape[0] // 2
    zoom = diff[c - 8:c + 9, c - 8:c + 9]
    lim = np.abs(zoom).max()
    ax.imshow(zoom, origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim,
              extent=(-8.5, 8.5, -8.5, 8.5))
    ax.set_title(f"fixnoise={fix}: e1 = {quadrupole_e1(diff, acf):+.4f}")
    ax.set_xlabel("lag x [pixels]")
axes[0].set_ylabel("lag y [pixels]")
fig.suptitle("noise autocorrelation, 1p minus 1m")
fig.tight_layout()
