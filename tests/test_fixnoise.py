"""fixnoise: halved weights, the added noise's variance, determinism, data-supplied fields."""

from __future__ import annotations

import numpy as np
import pytest

from mcalflow.config import MetacalConfig
from mcalflow.metacal import get_metacal
from mcalflow.metacal.fixnoise import fixnoise_fields, object_rng
from mcalflow.testing import noise_batch

SIGMA = 0.3


def test_weights_are_halved():
    batch = noise_batch(4, SIGMA)
    mcal = get_metacal(batch, MetacalConfig(fixnoise=True))
    np.testing.assert_array_equal(mcal.weight, 0.5 * batch.weight)
    plain = get_metacal(batch, MetacalConfig(fixnoise=False))
    np.testing.assert_array_equal(plain.weight, batch.weight)


def test_added_noise_has_the_image_variance():
    """On pure noise, the fixnoise term has the variance of the metacal'd image noise."""
    batch = noise_batch(24, SIGMA)
    for t in ("noshear", "1p"):
        with_fix = get_metacal(batch, MetacalConfig(fixnoise=True, seed=11)).image(t)
        without = get_metacal(batch, MetacalConfig(fixnoise=False)).image(t)
        inner = (slice(None), slice(8, -8), slice(8, -8))  # away from the zero-padded edges
        v_img = without[inner].var()
        v_added = (with_fix - without)[inner].var()
        assert abs(v_added / v_img - 1) < 0.05, (t, v_added, v_img)
        # and the total is twice the image's: the reason the weight is halved
        assert abs(with_fix[inner].var() / v_img - 2) < 0.1


def test_same_seed_bitwise_identical_and_seed_matters():
    batch = noise_batch(3, SIGMA)
    a = get_metacal(batch, MetacalConfig(seed=5)).images
    b = get_metacal(batch, MetacalConfig(seed=5)).images
    c = get_metacal(batch, MetacalConfig(seed=6)).images
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_noise_independent_of_batching():
    """The field is seeded by (seed, id): an object's images do not depend on its batch."""
    batch = noise_batch(6, SIGMA)
    whole = get_metacal(batch, MetacalConfig(seed=2)).images
    part = get_metacal(batch.subset(slice(3, 6)), MetacalConfig(seed=2)).images
    assert np.array_equal(whole[:, 3:6], part)


def test_field_is_each_objects_own_draw_times_its_sigma_map():
    """Object by object, the field is ``(seed, id)``'s normals times 1/sqrt(w) (the
    median positive weight where w <= 0), in any batch: with all weights positive and
    with some masked."""
    rng = np.random.default_rng(4)
    weight = rng.uniform(1e3, 1e4, (5, 9, 7))
    ids = np.array([3, 17, 2, 40, 8])
    masked = weight.copy()
    masked[1, 2:5, 3] = 0.0
    masked[3] = 0.0  # no good pixel: no noise
    for w in (weight, masked):
        field = fixnoise_fields(w, ids, 9)
        for i, object_id in enumerate(ids):
            good = w[i] > 0
            fill = np.median(w[i][good]) if good.any() else np.inf
            sigma = 1.0 / np.sqrt(np.where(good, w[i], fill))
            normals = object_rng(9, object_id).standard_normal(w.shape[1:])
            np.testing.assert_array_equal(field[i], normals * sigma)
            np.testing.assert_array_equal(fixnoise_fields(w[i:i + 1], ids[i:i + 1], 9)[0],
                                          field[i])


@pytest.mark.parametrize("engine,rtol", [("galsim", 1e-12), ("fourier", 1e-5)])
def test_data_noise_field_is_used_and_negation_negates_the_correction(engine, rtol):
    """Linear in the field: exact for GalSim; to single-precision rounding for the
    Fourier engine, which sums image and noise paths in k before one inverse FFT."""
    rng = np.random.default_rng(1)
    field = rng.normal(0, SIGMA, (3, 48, 48))
    base = noise_batch(3, SIGMA, noise=field)
    neg = noise_batch(3, SIGMA, noise=-field)
    off = get_metacal(base, MetacalConfig(fixnoise=False, engine=engine)).images
    plus = get_metacal(base, MetacalConfig(fixnoise=True, engine=engine)).images - off
    minus = get_metacal(neg, MetacalConfig(fixnoise=True, engine=engine)).images - off
    np.testing.assert_allclose(plus, -minus, atol=rtol * np.abs(plus).max())
    assert np.abs(plus).max() > 0.1 * SIGMA
