"""Bad input: flagged rows with named bits, no exception, one row per object."""

from __future__ import annotations

import numpy as np
import pytest

from mcalflow import MetacalConfig, StampBatch, StampError, measure_batch
from mcalflow import flags as F
from mcalflow.config import TYPES
from mcalflow.testing import ring_batch


def _bad_batch():
    good = ring_batch((0.0, 0.0), profiles=("exp",), hlrs=(0.5, 0.6))  # 8 objects
    image, weight = good.image.copy(), good.weight.copy()
    psf = good.psf.copy()
    row0, col0 = good.row0.copy(), good.col0.copy()
    image[1, 20, 20] = np.nan  # NaN pixel
    weight[2] = 0.0  # all-zero weight
    image[3] = 0.0  # empty image
    psf[4] = -psf[4]  # PSF with non-positive sum
    row0[5] = 60.0  # centre outside the stamp
    return StampBatch.from_arrays(image, weight, psf, row0=row0, col0=col0)


EXPECTED = {1: F.BAD_IMAGE, 2: F.NO_GOOD_PIXELS, 3: F.EMPTY_IMAGE, 4: F.BAD_PSF,
            5: F.CEN_OUTSIDE}


def test_bad_objects_are_flagged_rows():
    batch = _bad_batch()
    table = measure_batch(batch, MetacalConfig(fixnoise=False))
    assert table.num_rows == len(batch)
    flags = table.column("flags").to_numpy()
    for i, bit in EXPECTED.items():
        assert flags[i] & bit, (i, F.flagstr(flags[i]))
        for t in TYPES:
            ft = table.column(f"flags_{t}").to_numpy()[i]
            assert ft & F.NO_ATTEMPT and ft & bit
            assert np.isnan(table.column(f"e1_{t}").to_numpy()[i])
    for i in (0, 6, 7):
        assert flags[i] == 0
        assert np.isfinite(table.column("e1_noshear").to_numpy()[i])
    assert table.column("id").to_pylist() == list(range(8))


def test_strict_names_the_bad_objects():
    with pytest.raises(StampError, match=r"id 1: BAD_IMAGE.*id 4: BAD_PSF"):
        b = _bad_batch()
        StampBatch.from_arrays(b.image, b.weight, b.psf, row0=b.row0, col0=b.col0,
                               strict=True)


def test_structural_errors_are_clear():
    img = np.zeros((3, 48, 48))
    with pytest.raises(StampError, match="weight shape must match image"):
        StampBatch.from_arrays(img, np.ones((3, 48, 40)), np.ones((3, 25, 25)))
    with pytest.raises(StampError, match="psf must have one entry per object"):
        StampBatch.from_arrays(img, np.ones_like(img), np.ones((2, 25, 25)))
    with pytest.raises(StampError, match="jacobian must have shape"):
        StampBatch.from_arrays(img, np.ones_like(img), np.ones((25, 25)), jacobian=np.ones(3))
    with pytest.raises(StampError, match="image must be a 3-d stack"):
        StampBatch.from_arrays(np.zeros((48, 48)), np.ones((48, 48)), np.ones((25, 25)))


def test_flagstr_names_bits():
    assert F.flagstr(F.NO_ATTEMPT | F.BAD_PSF) == "NO_ATTEMPT|BAD_PSF"
    assert F.flagstr(0) == ""


def _reference_flags(image, weight, psf, noise):
    """The pixel rules of ``StampBatch.from_arrays``'s docstring, object by object."""
    out = []
    for img, w, p, nz in zip(image, weight, psf, noise, strict=True):
        bits = 0
        bad_w = ~np.isfinite(w) | (w < 0)
        good = ~bad_w & (w > 0)
        if bad_w.any():
            bits |= F.BAD_WEIGHT
        if (~np.isfinite(img) & good).any():
            bits |= F.BAD_IMAGE
        if not good.any():
            bits |= F.NO_GOOD_PIXELS
        elif not (np.isfinite(img) & (img != 0) & good).any():
            bits |= F.EMPTY_IMAGE
        if not np.isfinite(nz).all():
            bits |= F.BAD_NOISE
        if not (np.isfinite(p).all() and p.sum() > 0):
            bits |= F.BAD_PSF
        out.append(bits)
    return np.array(out)


def test_pixel_checks_follow_the_documented_rules_and_leave_the_inputs_alone():
    rng = np.random.default_rng(7)
    for _ in range(60):
        n, ny, nx = rng.integers(1, 7), rng.integers(4, 14), rng.integers(4, 14)
        image = rng.normal(size=(n, ny, nx))
        weight = rng.uniform(0, 2, size=(n, ny, nx))
        psf = rng.uniform(0, 1, size=(n, 5, 5))
        noise = rng.normal(size=(n, ny, nx))
        junk = {"image": (image, [np.nan, np.inf, -np.inf, 0.0]),
                "weight": (weight, [np.nan, np.inf, -1.0, 0.0, -0.0]),
                "psf": (psf, [np.nan, np.inf, -9.0]), "noise": (noise, [np.nan, np.inf])}
        for arr, values in junk.values():
            for _ in range(rng.integers(0, 4)):
                index = tuple(rng.integers(0, s) for s in arr.shape)
                arr[index] = values[rng.integers(len(values))]
        if rng.uniform() < 0.3:
            weight[0] = 0.0
        if rng.uniform() < 0.3:
            image[-1][weight[-1] > 0] = 0.0
        given = {name: arr.copy() for name, (arr, _) in junk.items()}
        batch = StampBatch.from_arrays(image, weight, psf, noise=noise)
        np.testing.assert_array_equal(batch.input_flags,
                                      _reference_flags(image, weight, psf, noise))
        for name, (arr, _) in junk.items():  # the caller's arrays are not modified
            np.testing.assert_array_equal(arr, given[name])
        # bad weights become 0 in the batch; the PSFs that pass have unit sum
        bad_w = ~np.isfinite(weight) | (weight < 0)
        assert np.all(batch.weight[bad_w] == 0.0)
        np.testing.assert_array_equal(batch.weight[~bad_w], weight[~bad_w])
        ok = (batch.input_flags & F.BAD_PSF) == 0
        np.testing.assert_allclose(batch.psf[ok].sum(axis=(1, 2)), 1.0, rtol=1e-12)
        assert np.all(batch.psf[~ok] == 0.0)
