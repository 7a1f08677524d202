"""Noisy paired-simulation validation (slow): m and c consistent with zero.

Paired +g/-g BDK galaxies with negated-noise members (DESIGN.md section 5), measured
through the pipeline; m and c must be consistent with zero within their jackknife
errors, and the uncalibrated shear must be far off (so the test can fail).
Run with ``pytest -m slow``.
"""

from __future__ import annotations

import dask
import pytest

from mcalflow.config import MetacalConfig
from mcalflow.pipeline import RunSpec, run_survey
from mcalflow.sims.paths import shared_data_dir
from mcalflow.stats.bias import paired_mc
from mcalflow.stats.sums import ShearSums

pytestmark = pytest.mark.slow
CUTS = ("s2n > 10 & T_ratio > 0.5 & flags == 0",)


@pytest.mark.parametrize("engine", ["fourier"])
def test_paired_bdk_m_and_c_consistent_with_zero(tmp_path, engine):
    if not (shared_data_dir() / "cosmos_fits").exists():
        pytest.skip(f"shared simulation data not found at {shared_data_dir()}")
    from mcalflow.sims.config import SimConfig
    from mcalflow.sims.runner import run_sim

    cfg = SimConfig(kind="bdk", n=3000, seed=21, shear=(0.02, 0.0), paired=True,
                    negate_noise=True)
    run_sim(cfg, tmp_path / "sim", workers=2, progress=False)
    spec = RunSpec(inputs=[str(tmp_path / "sim")], out=str(tmp_path / "run"),
                   config=MetacalConfig(engine=engine, seed=5), cuts=CUTS, npatch=50,
                   batch_size=250, paired=True)
    with dask.config.set(scheduler="processes", num_workers=2):
        run_survey(spec, progress=False)
    sums = ShearSums.open(tmp_path / "run" / "sums.nc")
    mc = paired_mc(sums, (0.02, 0.0)).iloc[0]
    assert mc["m_err"] < 0.03
    assert abs(mc["m"]) < 4 * mc["m_err"], mc
    assert abs(mc["c2"]) < 4 * mc["c2_err"], mc
    # without the response the paired mean shape is nowhere near the shear
    e1 = [ShearSums(sums.dataset.sel(half=h, drop=True)).estimate()["e1"].iloc[0]
          for h in ("plus", "minus")]
    m_uncalibrated = (e1[0] - e1[1]) / (2 * 0.02) - 1
    assert abs(m_uncalibrated) > 0.05 + 4 * mc["m_err"], m_uncalibrated
