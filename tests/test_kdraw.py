"""The k-space BDK renderer against GalSim's drawImage, pixel by pixel.

GalSim's defaults (folding_threshold 5e-3, maxk_threshold 1e-3) move bright, large
galaxies by up to ~1e-2 sigma, so the reference is GalSim with tight GSParams; the
renderer must agree with it to 1e-3 of the noise sigma for every model of the design
(stars, knots, rotated and sheared members, the largest bulges).
"""

from __future__ import annotations

from dataclasses import replace

import galsim
import numpy as np
import pytest

from mcalflow.sims import kdraw
from mcalflow.sims import render as R
from mcalflow.sims.config import SimConfig
from mcalflow.sims.galaxies import N_KNOTS

pytestmark = pytest.mark.needs_shared_data

TIGHT = galsim.GSParams(maximum_fft_size=32768, folding_threshold=1e-5,
                        maxk_threshold=1e-7, kvalue_accuracy=1e-9)



def _objects(cfg: SimConfig, n: int) -> list:
    """``n`` objects of the design: the first star, the largest and the brightest
    galaxies of the first 200, and the first others."""
    objs = [R.draw_object(cfg, i) for i in range(200)]
    stars = [o for o in objs if o.params.is_star][:1]
    gals = [o for o in objs if not o.params.is_star]
    big = max(gals, key=lambda o: o.params.hlr)
    bright = max(gals, key=lambda o: o.params.flux)
    picked = {o.index: o for o in [*stars, big, bright, *gals[:n]]}
    return list(picked.values())[:n + 3]


def test_kspace_equals_galsim_drawimage(monkeypatch):
    cfg = SimConfig(kind="bdk", n=200, stars=0.1, paired=True, rotate=True, seed=4)
    ref = replace(cfg, renderer="galsim")
    monkeypatch.setattr(R, "GSPARAMS", TIGHT)
    worst = 0.0
    for obj in _objects(cfg, 5):
        for m in cfg.members:
            ours = R.render_noiseless(cfg, obj, m)
            theirs = R.render_noiseless(ref, obj, m)
            assert ours.shape == theirs.shape == (cfg.box_size, cfg.box_size)
            worst = max(worst, float(np.abs(ours - theirs).max()))
    assert worst < 1e-3 * cfg.noise_sigma, worst


def test_noiseless_point_source_keeps_its_flux():
    # on a stamp much larger than the PSF every pixel of the flux is inside
    rend = kdraw.BDKRenderer(3.5, 0.9, 0.0, 0.025, 101, 0.263, 1.0)
    for offset in [(0.0, 0.0), (0.37, -0.21)]:
        img = rend.render([(1000.0, kdraw.POINT, 0.0, np.eye(2))], None, 0.0, offset)
        assert img.sum() == pytest.approx(1000.0, rel=2e-6)
        cy, cx = np.unravel_index(np.argmax(img), img.shape)
        assert (cy, cx) == (50 + round(offset[1]), 50 + round(offset[0]))


def test_moffat_and_dev_transforms_match_galsim():
    moffat = galsim.Moffat(beta=3.5, fwhm=0.9).shear(g1=0.0, g2=0.025)
    rd = galsim.Moffat(beta=3.5, fwhm=0.9).scale_radius
    for kx, ky in [(0.0, 0.0), (1.3, -0.4), (4.0, 7.0), (-9.0, 2.5)]:
        ours = kdraw.moffat_ft(np.array(kx), np.array(ky), 3.5, rd, 0.0, 0.025)
        assert float(ours) == pytest.approx(moffat.kValue(kx, ky).real, abs=1e-9)
    dev = galsim.DeVaucouleurs(half_light_radius=1.0)
    table = kdraw.dev_table()
    for q in [0.0, 0.5, 3.0, 40.0]:
        assert table[round(q / kdraw.DEV_DQ)] == pytest.approx(dev.kValue(q, 0.0).real,
                                                               abs=2e-5)


def test_knots_move_as_galsim_moves_them():
    t = kdraw.shear_matrix(0.02, -0.01) @ kdraw.rotation_matrix(np.pi / 2) \
        @ kdraw.shear_matrix(0.3, 0.1)
    knots = galsim.RandomKnots(N_KNOTS, half_light_radius=0.7, flux=1.0,
                               rng=galsim.BaseDeviate(5))
    moved = knots.shear(g1=0.3, g2=0.1).rotate(90 * galsim.degrees).shear(g1=0.02, g2=-0.01)
    np.testing.assert_allclose(kdraw.knot_points(0.7, 5) @ t.T, moved.points, atol=1e-12)


def test_rg_is_drawn_by_galsim_only():
    with pytest.raises(ValueError, match="GalSim only"):
        SimConfig(kind="rg", renderer="kspace")
    assert SimConfig(kind="rg").renderer == "galsim"
    assert SimConfig(kind="bdk").renderer == "kspace"
