"""Two-point responses and response-weighted means against brute force."""

import numpy as np
import pytest

from mcalflow.stats.response import response_weighted_mean, two_point_response
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import brute_force_shear, synthetic_catalog

STEP = 0.01


def test_two_point_response_brute_force():
    a = synthetic_catalog(20000, seed=1, npatch=8)
    b = synthetic_catalog(15000, seed=2, npatch=10)
    sa = ShearSums.from_table(a, ["s2n > 10", "s2n > 20"], patch="patch")
    sb = ShearSums.from_table(b, ["s2n > 15"], patch="patch")
    res = two_point_response(sa, sb)
    ra, rb = brute_force_shear(a, 10).R, brute_force_shear(b, 15).R
    np.testing.assert_allclose(res.R_a, ra, rtol=1e-9)
    np.testing.assert_allclose(res.R_b, rb, rtol=1e-9)
    np.testing.assert_allclose(res.RR, np.outer(np.diag(ra), np.diag(rb)), rtol=1e-9)
    np.testing.assert_allclose(res.RR_scalar, np.trace(ra) * np.trace(rb) / 4, rtol=1e-9)
    # jackknife over the union of patches, dropping patch k from both samples
    samples = np.array(
        [
            np.trace(brute_force_shear(a, 10, a["patch"] != k).R)
            * np.trace(brute_force_shear(b, 15, b["patch"] != k).R)
            / 4
            for k in range(10)
        ]
    )
    var = 9 / 10 * ((samples - samples.mean()) ** 2).sum()
    np.testing.assert_allclose(res.RR_scalar_err, np.sqrt(var), rtol=1e-8)
    assert res.npatch == 10
    # auto: <R>^2, and another cut of the same sums
    auto = two_point_response(sa, cut_a="s2n > 20")
    r20 = brute_force_shear(a, 20).R
    np.testing.assert_allclose(auto.RR_scalar, (np.trace(r20) / 2) ** 2, rtol=1e-9)
    cross = two_point_response(sa, cut_a="s2n > 10", cut_b="s2n > 20")
    np.testing.assert_allclose(cross.RR_scalar, np.trace(ra) * np.trace(r20) / 4, rtol=1e-9)
    no_sel = two_point_response(sa, correct_selection=False)
    assert no_sel.RR_scalar > res.RR_scalar  # R_S < 0 for an S/N cut here


def test_response_weighted_mean():
    cat = synthetic_catalog(30000, seed=3, npatch=6)
    rng = np.random.default_rng(0)
    cat["z"] = rng.uniform(0.2, 1.5, len(cat["id"]))
    cat["z"][:7] = np.nan
    cat["w"] = rng.uniform(0.5, 1.5, len(cat["id"]))
    s = ShearSums.from_table(cat, ["s2n > 10"], patch="patch", weight="w", assoc=["z"])
    res = response_weighted_mean(s, "z").loc["s2n > 10"]
    rbar = 0.5 * ((cat["e1_1p"] - cat["e1_1m"]) + (cat["e2_2p"] - cat["e2_2m"])) / (2 * STEP)
    ok = (cat["s2n_noshear"] > 10) & np.isfinite(cat["z"])
    wr = (cat["w"] * rbar)[ok]
    np.testing.assert_allclose(res["mean"], np.sum(wr * cat["z"][ok]) / wr.sum(), rtol=1e-10)
    np.testing.assert_allclose(
        res.mean_w, np.average(cat["z"][ok], weights=cat["w"][ok]), rtol=1e-10
    )
    np.testing.assert_allclose(res.Rbar, wr.sum() / cat["w"][ok].sum(), rtol=1e-10)
    assert 0 < res.mean_err < 0.05


def test_response_weighted_mean_needs_assoc():
    s = ShearSums.from_table(synthetic_catalog(100), "all")
    with pytest.raises(ValueError, match="assoc"):
        response_weighted_mean(s)
