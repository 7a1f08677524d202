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
