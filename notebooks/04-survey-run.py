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
# # A survey run from Python: a Dask cluster, `run_survey`, mergeable sums
#
# `mcalflow run` is a thin layer over `mcalflow.pipeline.run_survey(spec, client)`.
# This notebook drives it from Python: a Dask cluster and its dashboard, two small
# "surveys" measured separately, their `ShearSums` added by hand, new cuts from the
# catalogs with `summarize_catalog`, and the jackknife patches on the sky.
#
# **Size knob:** `MCALFLOW_NB_N` galaxies per survey (default 400).

# %%
import contextlib
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from distributed import Client

from mcalflow import StampBatch
from mcalflow.io import read_catalog, write_meds
from mcalflow.pipeline import RunSpec, run_survey, summarize_catalog
from mcalflow.pipeline.cluster import dask_client
from mcalflow.stats import ShearSums
from mcalflow.testing import exponential_batch

N = int(os.environ.get("MCALFLOW_NB_N", "400"))
N = 4 * max(2, N // 4)
WORK = Path(os.environ.get("MCALFLOW_NB_WORK", "work")) / "04-survey-run"
WORK.mkdir(parents=True, exist_ok=True)
SHEAR = (0.02, 0.0)
CUTS = ("flags == 0", "s2n > 15 & flags == 0")
NPATCH = 8
print(f"{N} galaxies per survey, outputs in {WORK}")

# %% [markdown]
# ## A Dask cluster, and a client connected to its scheduler
#
# `mcalflow.pipeline.cluster.dask_client` is what `mcalflow run` uses: a LocalCluster of
# single-threaded worker processes with the workers' malloc settings, **everything on
# 127.0.0.1** (Dask has no authentication: a dashboard or scheduler on a public
# interface lets anyone see, or run code in, your session). The dashboard link works
# from this machine, or through `ssh -L 8787:127.0.0.1:PORT host` from yours.
#
# Any running scheduler is reached the same way with `distributed.Client(address)`; a
# remote one over TLS with `Client("tls://host:8786", security=Security(tls_ca_file=...,
# tls_client_cert=..., tls_client_key=..., require_encryption=True))`, or
# `dask_client(scheduler=..., security=...)`, which checks the certificates and the
# address first. `deploy/` has the clusters (SLURM, PBS, Kubernetes) and their TLS set-up.

# %%
session = contextlib.ExitStack()  # closed in the last cell
client = session.enter_context(dask_client(workers=2))
print(f"dashboard: {client.dashboard_link}")

# %%
address = client.scheduler.address
with Client(address) as other:  # a second client of the same scheduler
    workers = other.scheduler_info(n_workers=-1)["workers"]
    print(f"connected to {address}: {len(workers)} workers, on",
          sorted({w.rsplit(':', 1)[0] for w in workers}))

# %% [markdown]
# ## Two surveys on the sky
#
# Each survey is a MEDS file of exponential galaxies (the `mcalflow demo` simulation)
# with sky positions, survey A east of survey B and noisier (S/N ~ 20 against ~ 40),
# both sheared by `g1 = 0.02`. Real inputs are MEDS files or Zarr stamp stores
# (`mcalflow.io`).

# %%


def survey(path: Path, ra0: float, noise: float, seed: int) -> Path:
    """Write one survey of N galaxies in a 2 x 2 degree field centred on (ra0, 0)."""
    sim = exponential_batch(N, SHEAR, noise=noise, seed=seed)
    rng = np.random.default_rng(seed)
    # the four rotations of a galaxy share its position, so a sky patch keeps whole rings
    ra = np.repeat(ra0 + rng.uniform(-1, 1, N // 4), 4)
    dec = np.repeat(rng.uniform(-1, 1, N // 4), 4)
    batch = StampBatch.from_arrays(sim.image, sim.weight, sim.psf, row0=sim.row0,
                                   col0=sim.col0, ids=sim.ids, ra=ra, dec=dec)
    write_meds(path, batch, overwrite=True)
    return path


inputs = {"A": survey(WORK / "survey-a.fits", 12.0, noise=4.0, seed=1),  # S/N ~ 17-22
          "B": survey(WORK / "survey-b.fits", 9.0, noise=2.0, seed=2)}  # S/N ~ 35-43

# %% [markdown]
# ## `run_survey` from Python
#
# A `RunSpec` holds everything but the cluster (inputs, output directory, metacal
# configuration, cuts, jackknife patches, batch size). `run_survey` plans from the file
# headers, measures the parts on the workers (each writes its Parquet part), and
# tree-reduces the `ShearSums`: nothing on the driver grows with the number of objects.
# Re-running resumes; `overwrite=True` starts afresh.

# %%
results = {}
for name, path in inputs.items():
    spec = RunSpec(inputs=[str(path)], out=str(WORK / f"run-{name}"), cuts=CUTS,
                   npatch=NPATCH, batch_size=max(8, N // 8), overwrite=True)
    results[name] = run_survey(spec, client=client, progress=False)
    print(name, f"{results[name].summary['objects']} objects in "
          f"{results[name].summary['seconds']:.1f} s; jackknife: "
          f"{results[name].summary['patches']}")

results["A"].sums.estimate()[["N", "R11", "R22", "g1", "g1_err", "g2", "g2_err"]]

# %% [markdown]
# ## Merging sums by hand
#
# Every variable of a `ShearSums` is a plain sum over objects (`xarray.Dataset` with
# dims patch, cut, type, comp), so two runs combine with `+`, and the estimate of the
# sum is the estimate of both surveys together. Patch `k` of the merged sums holds
# patch `k` of each survey: still whole groups of objects, so the jackknife holds.

# %%
merged = results["A"].sums + results["B"].sums
print("merged:", merged)
merged.estimate()[["N", "R11", "R22", "RS11", "g1", "g1_err", "g2", "g2_err"]]

# %%
# the merged sums equal the sums of the two catalogs read together (small here; at
# scale the rows stay on the workers)
both = ShearSums.from_table(
    read_catalog([p for n in ("A", "B") for p in sorted((WORK / f"run-{n}" / "catalog")
                                                        .glob("*.parquet"))]),
    cuts=list(CUTS), patch="patch", step=0.01, npatch=NPATCH)
same = np.allclose(both.estimate()["g1"], merged.estimate()["g1"], rtol=1e-10, atol=0)
print(f"merged sums == sums of both catalogs: {same}")
assert same

# %% [markdown]
# ## New cuts without re-measuring: `summarize_catalog`
#
# A reduction over the Parquet parts on the cluster (`mcalflow summarize DIR --cut ...`
# from the shell): each task reads the columns the cuts need from its parts and sums
# them. Cuts are checked (names, a boolean result) before any work.

# %%
new_cuts = ["s2n > 19 & flags == 0", "s2n > 19 & T_ratio > 2 & flags == 0"]
resummed, _ = summarize_catalog(str(WORK / "run-A"), new_cuts, client=client)
resummed.estimate()[["N", "R11", "RS11", "g1", "g1_err"]]

# %% [markdown]
# ## Jackknife patches on the sky
#
# With sky positions the run fits `npatch` patches by k-means on (ra, dec) (the plan
# says how it made them), and every object carries its patch in the catalog. Errors
# come from leave-one-patch-out sums, `total - patch_k`: O(patches), never O(objects).
# The number of objects per patch is in the sums themselves.

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), width_ratios=(1.4, 1))
for name, marker in (("A", "o"), ("B", "s")):
    cat = read_catalog(str(WORK / f"run-{name}" / "catalog"),
                       columns=["ra", "dec", "patch"]).to_pandas()
    axes[0].scatter(cat["ra"], cat["dec"], c=cat["patch"] % NPATCH, cmap="tab10", s=8,
                    marker=marker, vmin=0, vmax=9, label=f"survey {name}")
axes[0].set(xlabel="ra [deg]", ylabel="dec [deg]", title="objects coloured by jackknife patch")
axes[0].invert_xaxis()
axes[0].legend(fontsize=8)
counts = merged.dataset["nobj"].sel(type="noshear").isel(cut=0)
axes[1].bar(counts["patch"].values, counts.values)
axes[1].set(xlabel="patch", ylabel="objects (flags == 0)",
            title=f"merged sums: {len(merged.patches)} patches")
fig.tight_layout()

# %%
session.close()  # the client and its LocalCluster
