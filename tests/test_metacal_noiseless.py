"""Noiseless shear recovery: every kernel x estimator, diagonal and rotated WCS, odd stamps.

With no noise and each galaxy in a ring of 4 orientations, metacal must recover the
applied shear to |m| < 5e-4 and |c| < 1e-5 (what remains is the alpha g^2 term).
"""

from __future__ import annotations

import numpy as np
import pytest

from mcalflow.config import ESTIMATORS, KERNELS, MetacalConfig
from mcalflow.measurement import measure_types
from mcalflow.metacal import get_metacal
from mcalflow.testing import PIXEL_JACOBIAN, brute_force_shear, ring_batch, rotated_jacobian

G = 0.02
ENGINES = ("galsim", "fourier")
GEOMETRIES = {
    "diagonal48": (PIXEL_JACOBIAN, 48),
    "rotated-wcs48": (rotated_jacobian(), 48),
    "diagonal51": (PIXEL_JACOBIAN, 51),
}
_CACHE: dict = {}


def _shear(results: dict, step: float):
    """:func:`brute_force_shear` of ``measure_types`` results (no selection)."""
    columns = {f"{q}_{t}": res[q] for t, res in results.items() for q in ("e1", "e2")}
    return brute_force_shear(columns, step=step)


def _measure(engine, kernel, geometry, shear):
    """Metacal images once per (engine, kernel, geometry, shear); estimators reuse them."""
    key = (engine, kernel, geometry, shear)
    if key not in _CACHE:
        jac, stamp = GEOMETRIES[geometry]
        batch = ring_batch(shear, jacobian=jac, stamp=stamp)
        cfg = MetacalConfig(kernel=kernel, fixnoise=False, engine=engine)
        _CACHE[key] = (batch, get_metacal(batch, cfg))
    return _CACHE[key]


def _bias(engine, kernel, estimator, geometry):
    ms, cs = [], []
    for comp, shear in ((0, (G, 0.0)), (1, (0.0, G))):
        batch, mcal = _measure(engine, kernel, geometry, shear)
        cfg = MetacalConfig(kernel=kernel, estimator=estimator, fixnoise=False, engine=engine)
        results = measure_types(batch, mcal, cfg)
        for res in results.values():
            assert np.all(res["flags"] == 0)
        g = _shear(results, cfg.step).g
        ms.append(g[comp] / G - 1)
        cs.append(g[1 - comp])
    return np.array(ms), np.array(cs)


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("engine", ENGINES)
def test_noiseless_recovery(engine, kernel, estimator, geometry):
    m, c = _bias(engine, kernel, estimator, geometry)
    assert np.all(np.abs(m) < 5e-4), f"m = {m}"
    assert np.all(np.abs(c) < 1e-5), f"c = {c}"


def test_uncalibrated_am_is_far_off():
    """Without R the am distortion is ~2x the shear: the test can tell calibration."""
    batch, mcal = _measure("galsim", "fitgauss", "diagonal48", (G, 0.0))
    cfg = MetacalConfig(fixnoise=False)
    results = measure_types(batch, mcal, cfg)
    R = _shear(results, cfg.step).R
    assert 0.1 < R[0, 0] < 2.5
    assert abs(np.mean(results["noshear"]["e1"]) / G - 1) > 0.2
