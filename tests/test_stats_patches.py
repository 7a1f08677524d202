"""Jackknife patches: deterministic, order independent, compact and balanced."""

import numpy as np
import pytest

from mcalflow.stats.patches import (
    assign_patches,
    fit_patch_centers,
    patches_from_groups,
    radec_to_xyz,
    sample_positions,
)


@pytest.fixture(scope="module")
def sky():
    rng = np.random.default_rng(0)
    n = 40000
    ra = rng.uniform(10, 70, n)
    dec = np.degrees(np.arcsin(rng.uniform(np.sin(np.radians(-40)), np.sin(np.radians(-10)), n)))
    return ra, dec


def test_centres_independent_of_row_order(sky):
    ra, dec = sky
    c1 = fit_patch_centers(ra, dec, 30, max_sample=20000)
    perm = np.random.default_rng(1).permutation(len(ra))
    c2 = fit_patch_centers(ra[perm], dec[perm], 30, max_sample=20000)
    np.testing.assert_array_equal(c1, c2)
    # assignment is per row: splitting into partitions changes nothing
    whole = assign_patches(ra, dec, c1)
    parts = np.concatenate(
        [assign_patches(ra[s], dec[s], c1) for s in np.array_split(np.arange(len(ra)), 7)]
    )
    np.testing.assert_array_equal(whole, parts)


def test_patches_compact_and_balanced(sky):
    ra, dec = sky
    centres = fit_patch_centers(ra, dec, 30)
    p = assign_patches(ra, dec, centres)
    counts = np.bincount(p, minlength=30)
    assert counts.min() > 0.6 * counts.mean() and counts.max() < 1.4 * counts.mean()
    # compact: every object is closer to its own centre than the patch size scale
    xyz = radec_to_xyz(ra, dec)
    dist = np.degrees(np.arccos(np.clip(np.sum(xyz * centres[p], axis=1), -1, 1)))
    area = 60 * (np.sin(np.radians(-10)) - np.sin(np.radians(-40))) * 180 / np.pi
    assert dist.max() < 2.0 * np.sqrt(area / 30)


def test_nonfinite_positions():
    p = assign_patches([10.0, np.nan], [0.0, 1.0], np.array([[1.0, 0, 0]]))
    np.testing.assert_array_equal(p, [0, -1])


def test_groups():
    g = np.arange(10000)
    for method in ("hash", "mod"):
        p = patches_from_groups(g, 50, method=method)
        assert p.min() >= 0 and p.max() < 50
        np.testing.assert_array_equal(p, patches_from_groups(g, 50, method=method))
        counts = np.bincount(p, minlength=50)
        assert counts.min() > 140 and counts.max() < 260
    np.testing.assert_array_equal(patches_from_groups(g, 7, "mod"), g % 7)
    assert not np.array_equal(patches_from_groups(g, 7, "hash"), g % 7)
    with pytest.raises(ValueError):
        patches_from_groups(g, 7, "other")


def test_fit_from_partition_samples_equals_whole(sky):
    ra, dec = sky
    whole = fit_patch_centers(ra, dec, 20, max_sample=5000)
    parts = [sample_positions(ra[s], dec[s], 5000) for s in np.array_split(np.arange(len(ra)), 5)]
    sub_ra = np.concatenate([p[0] for p in parts])
    sub_dec = np.concatenate([p[1] for p in parts])
    np.testing.assert_array_equal(fit_patch_centers(sub_ra, sub_dec, 20, max_sample=5000), whole)
