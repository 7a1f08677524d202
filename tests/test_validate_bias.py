"""A streamed validation of the paper's design measures m consistent with zero at its
own jackknife error (issue 11 item 6): a few hundred objects in the fast suite, 20 000
in the slow one (``pytest -m slow``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

CUTS = ("s2n > 10 & flags == 0", "s2n > 19 & flags == 0")



def _validate(tmp_path, n: int, workers: int, npatch: int) -> dict:
    """Run ``mcalflow validate bdk`` (+/-g, +/-noise) and return its summary.json."""
    from mcalflow.cli import main

    (tmp_path / "run.yaml").write_text(
        f"npatch: {npatch}\nbatch_size: 250\nseed: 3\ncuts: {list(CUTS)}\n")
    out = tmp_path / "val"
    assert main(["validate", "bdk", "--n", str(n), "--seed", "21", "--shear", "0.02", "0",
                 "--negate-noise", "--out", str(out), "--config", str(tmp_path / "run.yaml"),
                 "--workers", str(workers), "--no-progress"]) == 0
    return json.loads((out / "summary.json").read_text())


def _check(summary: dict, n: int, max_err: float, nsigma: float) -> None:
    assert summary["objects"] == 4 * n
    assert [r["cut"] for r in summary["mc_selection_corrected"]] == list(CUTS)
    for row in summary["mc_selection_corrected"]:
        assert np.isfinite(row["m"]) and 0 < row["m_err"] < max_err, row
        assert abs(row["m"]) < nsigma * row["m_err"], row
        for c in ("c1", "c2"):
            assert abs(row[c]) < nsigma * row[f"{c}_err"], row


@pytest.mark.needs_shared_data
def test_small_streamed_validation_is_unbiased(tmp_path):
    # 200 galaxies x 4 members in this process: a plumbing check with a real m (the
    # selection response of 200 galaxies is noisy: sigma_m ~ 0.2 at S/N > 10)
    _check(_validate(tmp_path, 200, workers=1, npatch=50), 200, max_err=0.5, nsigma=4)


@pytest.mark.slow
@pytest.mark.needs_shared_data
def test_streamed_validation_of_20k_objects_is_unbiased(tmp_path):
    # 5000 galaxies x 4 members on LocalCluster(2): sigma_m ~ 1e-2 at S/N > 10
    _check(_validate(tmp_path, 5000, workers=2, npatch=100), 5000, max_err=0.03, nsigma=3)
