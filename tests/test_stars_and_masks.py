"""Stars have zero response; masked pixels are replaced by the Gaussian model."""

from __future__ import annotations

import galsim
import numpy as np

from mcalflow import MetacalConfig, StampBatch, measure_batch
from mcalflow.metacal.missing import replace_masked
from mcalflow.stamps import pixel_jacobian
from mcalflow.testing import ring_batch, star_batch


def test_stars_have_zero_response():
    """Paper section 7.2.2: for images of the PSF, mean R11 and R22 are consistent with 0."""
    table = measure_batch(star_batch(60, noise=0.02, flux=60.0), MetacalConfig(seed=3))
    col = {name: table.column(name).to_numpy() for name in table.column_names}
    ok = np.all([col[f"flags_{t}"] == 0 for t in ("noshear", "1p", "1m", "2p", "2m")], axis=0)
    assert ok.mean() > 0.95
    for a, p, m in (("e1", "1p", "1m"), ("e2", "2p", "2m")):
        r = (col[f"{a}_{p}"][ok] - col[f"{a}_{m}"][ok]) / 0.02
        err = r.std(ddof=1) / np.sqrt(ok.sum())
        assert abs(r.mean()) < 4 * err + 1e-3, (r.mean(), err)
    # galaxies of the same S/N do respond: the test can fail
    gal = measure_batch(ring_batch((0.0, 0.0), profiles=("exp",), hlrs=(0.5,)),
                        MetacalConfig(fixnoise=False))
    r_gal = (gal.column("e1_1p").to_numpy() - gal.column("e1_1m").to_numpy()) / 0.02
    assert r_gal.mean() > 0.3


def test_mask_fill_is_exact_for_gaussians():
    """The fill is the adaptive-moments Gaussian: exact when the object is Gaussian."""
    psf = galsim.Gaussian(fwhm=0.9)
    gal = galsim.Gaussian(sigma=0.5, flux=100.0).shear(g1=0.1, g2=-0.2)
    img = galsim.Convolve(gal, psf).drawImage(nx=48, ny=48, scale=0.263, offset=(0.3, -0.1),
                                              method="no_pixel").array[None]
    bmask = np.zeros(img.shape, dtype=np.int32)
    bmask[0, :, 25] = 1
    bmask[0, 20, 30] = 1
    bad = np.where(bmask != 0, 1e4, img)
    jac = pixel_jacobian(0.263)[None]
    filled, weight, mfrac, flags = replace_masked(
        bad, np.full(img.shape, 1e8), bmask, jac, np.array([23.4]), np.array([23.8]))
    assert flags[0] == 0
    np.testing.assert_allclose(filled, img, atol=1e-7 * img.max())
    assert mfrac[0] == 49 / 48**2
    sym = replace_masked(bad, np.full(img.shape, 1e8), bmask, jac, np.array([23.4]),
                         np.array([23.8]), symmetrize=True)
    rotated = np.rot90(bmask[0] != 0)
    assert sym[2][0] == np.mean((bmask[0] != 0) | rotated)


def test_bad_column_replaced_by_model():
    clean = ring_batch((0.0, 0.0), profiles=("exp",), hlrs=(0.6,))
    bmask = np.zeros(clean.image.shape, dtype=np.int32)
    bmask[:, :, 28] = 1  # a bad column through the galaxy's outskirts
    image = np.where(bmask != 0, 1.0, clean.image)  # corrupted values
    cfg = MetacalConfig(fixnoise=False)
    ref = measure_batch(clean, cfg).column("e1_noshear").to_numpy()
    got = measure_batch(StampBatch.from_arrays(image, clean.weight, clean.psf, row0=clean.row0,
                                               col0=clean.col0, bmask=bmask), cfg)
    unmasked = measure_batch(StampBatch.from_arrays(image, clean.weight, clean.psf,
                                                    row0=clean.row0, col0=clean.col0), cfg)
    np.testing.assert_allclose(got.column("mfrac").to_numpy(), 48 / 48**2)
    assert np.all(got.column("flags").to_numpy() == 0)
    filled = np.abs(got.column("e1_noshear").to_numpy() - ref)
    corrupt = np.abs(unmasked.column("e1_noshear").to_numpy() - ref)
    assert np.all(filled < 0.01), filled
    assert np.all(corrupt > 10 * filled), (corrupt, filled)
