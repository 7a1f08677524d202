"""The shared formulas and jackknife of mcalflow.stats.shear, in named dims, against rows."""

import numpy as np
import pytest
import xarray as xr

from mcalflow.stats.estimate import leave_one_out as leave_one_out_arrays
from mcalflow.stats.estimate import shear_from_sums, sum_arrays
from mcalflow.stats.shear import (
    MINUS,
    PLUS,
    SHEAR_VARS,
    jackknife_covariance,
    jackknife_shear,
    leave_one_out,
    occupied,
    sel,
    shear_stats,
    variables,
)
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import brute_force_shear, synthetic_catalog

STEP = 0.01
CUTS = ["s2n > 12", "all"]
S2N_MIN = [12, None]  # the cuts as brute_force_shear reads them
NPATCH = 5


def matrix(v: xr.Variable) -> np.ndarray:
    """A response as ``[i, j]``."""
    return v.transpose("comp", "shear").values


def check(stats, want, at: dict) -> None:
    """ShearStats at ``at`` (dim -> position) against a BruteForceShear."""
    np.testing.assert_allclose(stats.e[at].values, want.e, rtol=1e-10)
    np.testing.assert_allclose(matrix(stats.R[at]), want.R_gamma, rtol=1e-9)
    np.testing.assert_allclose(matrix(stats.RS[at]), want.R_S, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(matrix(stats.response[at]), want.R, rtol=1e-9)
    np.testing.assert_allclose(stats.g[at].values, want.g, rtol=1e-9)


@pytest.fixture(scope="module")
def catalog():
    return synthetic_catalog(6000, seed=8, npatch=NPATCH)


@pytest.fixture(scope="module")
def sums(catalog):
    return ShearSums.from_table(catalog, CUTS, patch="patch", npatch=NPATCH, step=STEP)


def test_jackknife_shear_total_and_leave_one_out_match_the_rows(catalog, sums):
    tot, loo = jackknife_shear(sums)
    assert set(tot.g.dims) == {"cut", "shear"} and set(tot.e.dims) == {"cut", "comp"}
    assert set(tot.R.dims) == set(tot.RS.dims) == {"cut", "comp", "shear"}
    assert set(loo.g.dims) == {"cut", "patch", "shear"}
    for c, s2n_min in enumerate(S2N_MIN):
        check(tot, brute_force_shear(catalog, s2n_min, step=STEP), {"cut": c})
        for k in range(NPATCH):  # sample k: every patch but k
            rows = catalog["patch"] != k
            check(loo, brute_force_shear(catalog, s2n_min, rows, STEP), {"cut": c, "patch": k})


def test_without_selection_response_the_shear_inverts_R_alone(sums):
    tot, _ = jackknife_shear(sums, correct_selection=False)
    r = matrix(tot.R[{"cut": 0}])
    np.testing.assert_array_equal(matrix(tot.response[{"cut": 0}]), r)
    np.testing.assert_allclose(
        tot.g[{"cut": 0}].values, np.linalg.solve(r, tot.e[{"cut": 0}].values)
    )
    assert np.any(matrix(tot.RS[{"cut": 0}]) != 0)  # computed, just not applied


def test_paired_halves_are_the_sums_of_each_half():
    plus = synthetic_catalog(4000, g=(0.02, 0.0), seed=3, npatch=NPATCH)
    minus = synthetic_catalog(4000, g=(-0.02, 0.0), seed=3, npatch=NPATCH)
    halves = {
        name: ShearSums.from_table(cat, CUTS, patch="patch", npatch=NPATCH, half=name)
        for name, cat in (("plus", plus), ("minus", minus))
    }
    tot, loo = jackknife_shear(halves["plus"] + halves["minus"])
    for name, cat in (("plus", plus), ("minus", minus)):
        alone = ShearSums.from_table(cat, CUTS, patch="patch", npatch=NPATCH)
        tot1, loo1 = jackknife_shear(alone)
        for got, want in ((tot, tot1), (loo, loo1)):
            g = sel(got.g, half=name).transpose(*want.g.dims)
            np.testing.assert_allclose(g.values, want.g.values, rtol=1e-12)


def test_labels_not_positions():
    """A Dataset holding types, components and halves in another order: same numbers."""
    sums = ShearSums.from_table(synthetic_catalog(3000, seed=2, npatch=4), CUTS, patch="patch")
    paired = sums.dataset.expand_dims(half=["plus", "minus"]).copy(deep=True)
    paired["e_sel"][{"half": 1}] *= 1.1  # the halves differ
    shuffled = paired.isel(type=[3, 0, 4, 2, 1], comp=[1, 0], half=[1, 0])
    for a, b in zip(
        jackknife_shear(ShearSums(paired)), jackknife_shear(ShearSums(shuffled)), strict=True
    ):
        for f in ("e", "R", "RS", "response", "g"):
            x, y = getattr(a, f), getattr(b, f)
            np.testing.assert_array_equal(x.values, y.transpose(*x.dims).values, err_msg=f)
    occ = occupied(ShearSums(shuffled))
    assert set(occ.dims) == {"patch", "cut"} and occ.dtype == bool


def test_sel_by_label():
    v = xr.Variable(("type", "comp"), np.arange(10.0).reshape(5, 2))  # types in TYPES order
    assert sel(v, type="2p", comp="e2").values == 7.0
    plus = sel(v, type=PLUS)
    assert plus.dims == ("shear", "comp")
    np.testing.assert_array_equal(plus.values, [[2, 3], [6, 7]])  # 1p, 2p
    np.testing.assert_array_equal(sel(v, type=MINUS, comp="e1").values, [4, 8])  # 1m, 2m


def test_leave_one_out_is_total_minus_each_patch():
    x = xr.Variable(("cut", "patch"), np.arange(12.0).reshape(3, 4))
    tot, loo = leave_one_out({"x": x})
    np.testing.assert_array_equal(tot["x"].values, x.values.sum(1))
    assert loo["x"].dims == x.dims
    np.testing.assert_array_equal(loo["x"].values, x.values.sum(1)[:, None] - x.values)


def test_shear_stats_broadcasts_over_any_dims(sums):
    """Extra dims ride along: a stack of two copies gives each copy's numbers."""
    v = variables(sums.dataset, SHEAR_VARS)
    one = shear_stats(v, STEP)
    two = shear_stats({k: xr.Variable.concat([x, 2 * x], "copy") for k, x in v.items()}, STEP)
    for copy in (0, 1):  # doubling every sum leaves every mean unchanged
        np.testing.assert_allclose(
            two.g[{"copy": copy}].transpose(*one.g.dims).values, one.g.values, rtol=1e-14
        )


def test_jackknife_covariance():
    rng = np.random.default_rng(0)
    data = rng.normal(size=(3, 10))  # [cut, patch]
    x = xr.Variable(("cut", "patch"), data)
    k = data.shape[1]
    d = data - data.mean(1, keepdims=True)
    np.testing.assert_allclose(jackknife_covariance(x).values, (k - 1) / k * (d**2).sum(1))
    y = xr.Variable(("cut", "patch"), 2 * data + 1)
    np.testing.assert_allclose(
        jackknife_covariance(x, y).values, 2 * jackknife_covariance(x).values, rtol=1e-12
    )
    # unused samples are left out, whatever they hold; fewer than two give NaN
    use = np.ones(data.shape, bool)
    use[0, :4] = False
    use[1, 1:] = False
    data[0, :4] = np.nan
    got = jackknife_covariance(x.copy(data=data), occupied=xr.Variable(("cut", "patch"), use))
    d0 = data[0, 4:] - data[0, 4:].mean()
    np.testing.assert_allclose(got.values[0], 5 / 6 * (d0**2).sum())
    assert np.isnan(got.values[1]) and np.isfinite(got.values[2])
    # an occupied NaN sample is not hidden
    data[2, 0] = np.nan
    assert np.isnan(jackknife_covariance(x.copy(data=data)).values[2])


def test_array_forms_are_the_same_computation(sums):
    arr = sum_arrays(sums)  # [half=1, patch, cut, type(, comp)]
    parts = [leave_one_out_arrays(arr[v]) for v in SHEAR_VARS]
    tot, loo = jackknife_shear(sums)
    a_tot = shear_from_sums(*(p[0] for p in parts), STEP)
    a_loo = shear_from_sums(*(p[1] for p in parts), STEP)
    np.testing.assert_array_equal(a_tot.g[0], tot.g.transpose("cut", "shear").values)
    np.testing.assert_array_equal(a_loo.g[0], loo.g.transpose("patch", "cut", "shear").values)
    np.testing.assert_array_equal(
        a_loo.R[0], loo.R.transpose("patch", "cut", "comp", "shear").values
    )
