"""Paired m/c from halves, and the m/c and nonlinearity fits."""

import numpy as np
import pytest

from mcalflow.stats.bias import (
    fit_mc,
    fit_nonlinear,
    nonlinear_jackknife,
    paired_mc,
    weighted_lstsq,
)
from mcalflow.stats.estimate import jackknife_cov
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import paired_synthetic_sums, synthetic_catalog

CUTS = ["s2n > 10", "all"]
#: the paired synthetic design of these tests: 20 patches, one seed for both halves
PAIRED = dict(n=200_000, seed=3, npatch=20)


@pytest.mark.parametrize("g_true", [(0.02, 0.0), (0.0, 0.02), (0.015, -0.01)])
def test_paired_mc_recovers_injected_bias(g_true):
    m0, c0 = 0.02, np.array([3e-4, -2e-4])
    gt = np.asarray(g_true)
    sums = paired_synthetic_sums(CUTS, (1 + m0) * gt + c0, -(1 + m0) * gt + c0,
                                 **PAIRED, nring=2, ns2n=8)
    res = paired_mc(sums, g_true)
    row = res.loc["s2n > 10"]
    assert abs(row.m - m0) < max(4 * row.m_err, 2e-3), row
    assert abs(row.c1 - c0[0]) < 4 * row.c1_err and abs(row.c2 - c0[1]) < 4 * row.c2_err, row
    assert max(row.c1_err, row.c2_err) < 5e-5  # the injected c is a > 4 sigma detection
    for i in range(2):
        if gt[i] == 0:
            assert np.isnan(res.loc["all", f"m{i + 1}"])
        else:
            assert abs(res.loc["all", f"m{i + 1}"] - m0) < 1e-9
    # no cut: exact
    assert abs(res.loc["all", "m"] - m0) < 1e-9


def test_paired_mc_jackknife_matches_brute_force():
    g = np.array([0.02, 0.0])
    kw = PAIRED | {"n": 20_000}
    sums = paired_synthetic_sums(CUTS, g, -g, **kw)
    plus, minus = (synthetic_catalog(g=sign * g, **kw) for sign in (1, -1))
    res = paired_mc(sums, g).loc["s2n > 10"]

    def m_without(k):
        keep_p, keep_m = plus["patch"] != k, minus["patch"] != k
        gp = ShearSums.from_table({c: v[keep_p] for c, v in plus.items()}, CUTS).estimate()
        gm = ShearSums.from_table({c: v[keep_m] for c, v in minus.items()}, CUTS).estimate()
        return (gp.loc["s2n > 10", "g1"] - gm.loc["s2n > 10", "g1"]) / (2 * g[0]) - 1

    samples = np.array([[m_without(k)] for k in range(20)])
    np.testing.assert_allclose(res.m_err, np.sqrt(jackknife_cov(samples)[0, 0]), rtol=1e-8)
    assert res.npatch == 20


def test_paired_mc_needs_halves():
    s = ShearSums.from_table(synthetic_catalog(100), CUTS)
    with pytest.raises(ValueError, match="half"):
        paired_mc(s, (0.02, 0))
    sums = paired_synthetic_sums(CUTS, (0.02, 0), (-0.02, 0), **PAIRED | {"n": 1000})
    with pytest.raises(ValueError, match="nonzero"):
        paired_mc(sums, (0, 0))


def test_fit_mc_against_polyfit():
    rng = np.random.default_rng(0)
    gt = np.linspace(-0.05, 0.05, 40)
    sigma = rng.uniform(1e-4, 3e-4, gt.size)
    gm = (1 + 0.01) * gt + 2e-4 + rng.normal(0, sigma)
    fit = fit_mc(gt, gm, sigma)
    coef, cov = np.polyfit(gt, gm, 1, w=1 / sigma, cov="unscaled")
    np.testing.assert_allclose([fit.m, fit.c], [coef[0] - 1, coef[1]], rtol=1e-9)
    np.testing.assert_allclose(fit.cov, cov, rtol=1e-9)
    assert abs(fit.m - 0.01) < 4 * fit.m_err and abs(fit.c - 2e-4) < 4 * fit.c_err
    assert fit.dof == 38 and 0.5 < fit.chi2 / fit.dof < 1.5


def test_fit_nonlinear_against_polyfit():
    rng = np.random.default_rng(1)
    gamma = np.linspace(0.005, 0.1, 25)
    err = np.full(gamma.size, 2e-4)
    b = -1e-3 + 0.8 * gamma**2 + rng.normal(0, err)
    fit = fit_nonlinear(gamma, b, err)
    coef, cov = np.polyfit(gamma**2, b, 1, w=1 / err, cov="unscaled")
    np.testing.assert_allclose([fit.alpha, fit.m], coef, rtol=1e-9)
    np.testing.assert_allclose(fit.alpha_err, np.sqrt(cov[0, 0]), rtol=1e-9)
    assert abs(fit.alpha - 0.8) < 4 * fit.alpha_err


def test_nonlinear_jackknife_uses_the_shared_objects():
    """Runs of one seed at several shears: an injected alpha is recovered (large here, for
    the selection noise of the synthetic catalogs) and its error equals the spread of
    alpha over leave-one-patch-out refits done by hand."""
    m0, alpha0 = 2e-3, 30.0
    gammas = (0.02, 0.04, 0.06, 0.08)
    runs = []
    for gam in gammas:
        g = np.array([gam, 0.0]) * (1 + m0 + alpha0 * gam**2)
        runs.append(((gam, 0.0), paired_synthetic_sums(CUTS, g, -g, **PAIRED | {"n": 40_000})))
    fit, table = nonlinear_jackknife(runs, "s2n > 10")
    assert list(table["gamma"]) == list(gammas)
    assert abs(fit.alpha - alpha0) < 4 * fit.alpha_err and abs(fit.m - m0) < 4 * fit.m_err
    assert fit.alpha > 5 * fit.alpha_err and fit.dof == 2
    # by hand: drop patch k from every run, refit with the full sample's weights
    w = 1 / table["B_err"].to_numpy() ** 2
    X = np.column_stack([np.ones(4), np.array(gammas) ** 2])

    def alpha_without(k):
        keep = [p for p in range(20) if p != k]
        b = [paired_mc(ShearSums(s.dataset.isel(patch=keep)), g).loc["s2n > 10", "m"]
             for g, s in runs]
        return np.linalg.solve(X.T @ (w[:, None] * X), X.T @ (w * b))[1]

    samples = np.array([[alpha_without(k)] for k in range(20)])
    np.testing.assert_allclose(fit.alpha_err, np.sqrt(jackknife_cov(samples)[0, 0]), rtol=1e-6)
    with pytest.raises(ValueError, match="two or more"):
        nonlinear_jackknife(runs[:1], "s2n > 10")
    with pytest.raises(ValueError, match="cut"):
        nonlinear_jackknife(runs, "s2n > 99")


def test_lstsq_errors():
    with pytest.raises(ValueError, match="positive"):
        weighted_lstsq(np.ones((3, 1)), np.ones(3), [1, 0, 1])
    with pytest.raises(ValueError, match="at least"):
        fit_mc([0.01], [0.01], [1e-3])
