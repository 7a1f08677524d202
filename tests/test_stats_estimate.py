"""Estimates from sums: brute-force responses, selection correction, jackknife errors."""

import numpy as np
import pytest

from mcalflow.stats.estimate import format_table, jackknife_cov
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import brute_force_shear, synthetic_catalog

STEP = 0.01


def test_estimate_matches_brute_force_and_jackknife():
    cat = synthetic_catalog(20000, seed=4, npatch=12)
    s = ShearSums.from_table(cat, ["s2n > 15"], patch="patch", step=STEP)
    row = s.estimate().loc["s2n > 15"]
    e, R, RS, g = brute_force_shear(cat, 15, step=STEP)
    np.testing.assert_allclose([row.e1, row.e2], e, rtol=1e-10)
    np.testing.assert_allclose([[row.R11, row.R12], [row.R21, row.R22]], R, rtol=1e-9)
    np.testing.assert_allclose(
        [[row.RS11, row.RS12], [row.RS21, row.RS22]], RS, rtol=1e-9, atol=1e-12
    )
    np.testing.assert_allclose([row.g1, row.g2], g, rtol=1e-9)
    assert row.N == (cat["s2n_noshear"] > 15).sum()
    # jackknife: recompute gamma without each patch from the table itself
    loo = np.array([brute_force_shear(cat, 15, cat["patch"] != k, STEP).g for k in range(12)])
    k = len(loo)
    var = (k - 1) / k * ((loo - loo.mean(0)) ** 2).sum(0)
    np.testing.assert_allclose([row.g1_err, row.g2_err], np.sqrt(var), rtol=1e-8)
    np.testing.assert_allclose(
        jackknife_cov(loo), (k - 1) / k * np.cov(loo.T, ddof=0) * k, rtol=1e-10
    )
    # without R_S the shear uses R alone
    row0 = s.estimate(correct_selection=False).loc["s2n > 15"]
    np.testing.assert_allclose([row0.g1, row0.g2], np.linalg.solve(R, e), rtol=1e-9)
    assert "RS11" not in s.estimate(correct_selection=False).columns


def test_selection_response_recovers_shear():
    """Noise-free e^t, rotated pairs and stratified S/N: R_S removes the selection bias."""
    g = (0.01, -0.005)
    cat = synthetic_catalog(2_000_000, g=g, seed=11, nring=2, ns2n=16, npatch=40)
    s = ShearSums.from_table(cat, ["s2n > 10", "all"], patch="patch")
    corrected = s.estimate()
    biased = s.estimate(correct_selection=False)
    got = corrected.loc["s2n > 10", ["g1", "g2"]].to_numpy()
    assert np.all(np.abs(got - g) < 1e-4), got
    # uncorrected: S/N falls with |e|, so the cut removes shear-aligned shapes
    bad = biased.loc["s2n > 10", ["g1", "g2"]].to_numpy()
    assert np.all(np.abs(bad - g) > 5e-4) and abs(bad[0]) < abs(g[0]), bad
    # no cut: no selection response and an exact answer
    np.testing.assert_allclose(corrected.loc["all", ["g1", "g2"]].to_numpy(), g, atol=1e-12)
    rs = corrected.loc["s2n > 10", ["RS11", "RS22"]].to_numpy()
    assert np.all(rs < -0.02)


def test_jackknife_sigma_matches_scatter():
    """The jackknife error agrees with the scatter over 200 independent realizations."""
    g1, err = [], []
    for seed in range(200):
        cat = synthetic_catalog(2000, seed=1000 + seed, npatch=25)
        row = ShearSums.from_table(cat, ["s2n > 10"], patch="patch").estimate().iloc[0]
        g1.append([row.g1, row.g2])
        err.append([row.g1_err, row.g2_err])
    scatter = np.std(g1, axis=0, ddof=1)
    jack = np.sqrt(np.mean(np.square(err), axis=0))
    np.testing.assert_allclose(jack / scatter, 1.0, atol=0.15)


def test_empty_and_single_patch_give_nan_errors():
    cat = synthetic_catalog(500, seed=1, npatch=1)
    row = ShearSums.from_table(cat, ["s2n > 1e9", "all"], patch="patch").estimate()
    assert row.loc["s2n > 1e9", "N"] == 0 and np.isnan(row.loc["s2n > 1e9", "g1"])
    assert np.isfinite(row.loc["all", "g1"]) and np.isnan(row.loc["all", "g1_err"])


def test_format_table():
    cat = synthetic_catalog(1000, seed=2)
    text = ShearSums.from_table(cat, ["all", "s2n > 10"], patch="patch").format_table()
    assert "s2n > 10" in text and "g1_err" in text and "RS11" in text
    est = ShearSums.from_table(cat, "all").estimate()
    assert format_table(est, ["g1"]).splitlines()[0].split() == ["g1"]


@pytest.mark.parametrize("nan_fraction", [0.0, 0.1])
def test_shear_without_selection_is_exact(nan_fraction):
    cat = synthetic_catalog(5000, g=(0.03, 0.02), seed=5, nan_fraction=nan_fraction)
    row = ShearSums.from_table(cat, "flags == 0", patch="patch").estimate().iloc[0]
    # noise-free responses: only the (symmetric, flag-driven) selection remains
    assert np.isfinite(row.g1) and abs(row.g1 - 0.03) < 5 * row.g1_err + 1e-12
