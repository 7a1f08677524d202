"""Streamed validation (``mcalflow validate``): the same objects as written MEDS files,
resume by parts, a changed simulation refused, the members of a range in one task."""

from __future__ import annotations

import json
import os

import dask
import numpy as np
import pyarrow.parquet as pq
import pytest

from mcalflow.config import MetacalConfig
from mcalflow.sims.config import SimConfig
from mcalflow.testing import assert_sums_equal, assert_tables_equal

#: what the written and streamed runs share: 8 galaxies x 4 members, parts of 5 (the
#: second part of every member is a partial one), stars and bad pixels on
DESIGN = ["--n", "8", "--seed", "5", "--shear", "0.02", "0.0", "--negate-noise",
          "--stars", "0.25", "--bad-pixels", "0.5"]
RUN_YAML = "npatch: 4\nbatch_size: 5\nseed: 7\ncuts: ['flags == 0', 's2n > 5 & flags == 0']\n"
#: float32 pixels (``mcalflow sim --f4``) round each pixel, weight, noise and PSF value by
#: up to 2**-24 (6e-8) of itself. Through metacal and adaptive moments this design moved
#: T, T_ratio, flux and s2n by at most 1.5e-7 of their values and e1, e2 by at most 2.5e-7
#: (absolute; measured 2026-12-16): the tolerance is 1e-6 relative plus 1e-6 absolute
#: (about 16 float32 ulps), and flags, ids and patches must be equal
F4_RTOL, F4_ATOL = 1e-6, 1e-6


def _parts(run_dir) -> dict:
    """``{part file name: table sorted by id}`` of a run's catalog."""
    cat = os.path.join(run_dir, "catalog")
    return {name: pq.read_table(os.path.join(cat, name)).sort_by("id")
            for name in sorted(os.listdir(cat)) if name.endswith(".parquet")}


def _assert_close(a, b, label: str) -> None:
    for name in a.column_names:
        x, y = a.column(name).to_numpy(), b.column(name).to_numpy()
        if np.issubdtype(x.dtype, np.integer):
            np.testing.assert_array_equal(x, y, err_msg=f"{label} {name}")
        else:
            np.testing.assert_allclose(x, y, rtol=F4_RTOL, atol=F4_ATOL,
                                       err_msg=f"{label} {name}")


@pytest.mark.needs_shared_data
def test_streamed_objects_are_the_written_objects(tmp_path, capsys):
    """Object k of `mcalflow validate bdk` is object k of `mcalflow sim bdk` + `mcalflow run`.

    With the sims' default float64 MEDS pixels the catalog rows are equal bit for bit; with
    ``--f4`` to float32 rounding (:data:`F4_RTOL`, :data:`F4_ATOL`). A resumed validation
    with another seed is refused with what changed.
    """
    from mcalflow.cli import main

    (tmp_path / "run.yaml").write_text(RUN_YAML)
    config = ["--config", str(tmp_path / "run.yaml"), "--workers", "1", "--no-progress"]
    assert main(["validate", "bdk", *DESIGN, "--out", str(tmp_path / "streamed"), *config]) == 0
    printed = capsys.readouterr().out
    assert "m and c, with selection correction" in printed and "rendered and measured" in printed
    streamed = _parts(tmp_path / "streamed")
    assert len(streamed) == 4 * 2  # plus, minus, plus_neg, minus_neg x 2 parts

    for label, dtype in (("f8", []), ("f4", ["--f4"])):
        sim, run = tmp_path / f"sim_{label}", tmp_path / f"run_{label}"
        assert main(["sim", "bdk", *DESIGN, "--paired", "--out", str(sim), "--quiet",
                     *dtype]) == 0
        assert main(["run", str(sim), "--paired", "--out", str(run), *config]) == 0
        written = _parts(run)
        assert sorted(written) == sorted(streamed)  # part names: plus-0000000000.parquet ...
        for name, table in written.items():
            if dtype:
                _assert_close(streamed[name], table, name)
            else:
                assert_tables_equal(streamed[name], table)

    # the same numbers end to end (the sums add the same rows in another task order)
    a = json.loads((tmp_path / "streamed" / "summary.json").read_text())
    b = json.loads((tmp_path / "run_f8" / "summary.json").read_text())
    for ra, rb in zip(a["mc_selection_corrected"], b["mc_selection_corrected"], strict=True):
        assert ra["m"] == pytest.approx(rb["m"], rel=1e-9, abs=1e-12)
    # the fingerprint in run.json describes the simulation: another seed is refused
    recorded = json.loads((tmp_path / "streamed" / "run.json").read_text())
    assert recorded["fingerprints"]["plus"]["description"]["seed"] == 5
    capsys.readouterr()
    other = [*DESIGN]
    other[other.index("--seed") + 1] = "6"
    assert main(["validate", "bdk", *other, "--out", str(tmp_path / "streamed"), *config]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "seed 5 -> 6" in err and "--overwrite" in err


def _sync_validation(cfg, out, **kw):
    from mcalflow.pipeline.validate import run_validation, streamed_spec

    spec = streamed_spec(cfg, str(out), config=MetacalConfig(seed=3),
                         cuts=("flags == 0", "s2n > 5 & flags == 0"), npatch=3, batch_size=3,
                         **kw)
    with dask.config.set(scheduler="synchronous"):
        return run_validation(spec, progress=False)


@pytest.mark.needs_shared_data
def test_streamed_run_resumes_by_parts_and_refuses_a_changed_simulation(tmp_path):
    from mcalflow.errors import RunError
    from mcalflow.stats.sums import ShearSums

    cfg = SimConfig(kind="bdk", n=7, seed=9, paired=True, bad_pixels=0.3)
    _, first = _sync_validation(cfg, tmp_path / "v")
    assert first.summary["parts"] == 2 * 3 and first.summary["resumed_parts"] == 0
    before = _parts(tmp_path / "v")
    sums_before = ShearSums.open(tmp_path / "v" / "sums.nc")
    os.remove(tmp_path / "v" / "catalog" / "minus-0000000003.parquet")

    _, again = _sync_validation(cfg, tmp_path / "v")
    assert again.summary["resumed_parts"] == 5  # only the removed part was rendered again
    after = _parts(tmp_path / "v")
    assert sorted(after) == sorted(before)
    for name in before:
        assert_tables_equal(before[name], after[name])
    sums_after = ShearSums.open(tmp_path / "v" / "sums.nc")
    for name, var in sums_before.dataset.data_vars.items():
        np.testing.assert_array_equal(var.values, sums_after.dataset[name].values, err_msg=name)

    # `mcalflow summarize` re-cuts a streamed run from its parts (halves from run.json)
    from mcalflow.pipeline.run import summarize_catalog

    with dask.config.set(scheduler="synchronous"):
        resummed, shear = summarize_catalog(str(tmp_path / "v"), ["flags == 0"])
    assert shear == (0.02, 0.0) and resummed.has_half
    np.testing.assert_array_equal(resummed.dataset["nobj"].values,
                                  sums_after.dataset["nobj"].sel(cut=["flags == 0"]).values)

    # a run in progress: --partial sums the ranges every member has, and only those
    import shutil

    from mcalflow.pipeline.run import complete_prefix

    shutil.copytree(tmp_path / "v", tmp_path / "prefix")
    os.remove(tmp_path / "v" / "catalog" / "minus-0000000003.parquet")
    assert complete_prefix(str(tmp_path / "v")) == 3
    for name in ("plus-0000000003", "plus-0000000006", "minus-0000000003", "minus-0000000006"):
        os.remove(tmp_path / "prefix" / "catalog" / f"{name}.parquet")
    with dask.config.set(scheduler="synchronous"):
        part, _ = summarize_catalog(str(tmp_path / "v"), ["all"], partial=True)
        ref, _ = summarize_catalog(str(tmp_path / "prefix"), ["all"], partial=True)
    assert_sums_equal(part, ref)  # plus-3 and plus-6 (without their minus) left out

    from dataclasses import replace

    for changed, what in ((replace(cfg, seed=10), "seed 9 -> 10"),
                          (replace(cfg, bad_pixels=0.4), "bad_pixels 0.3 -> 0.4"),
                          (replace(cfg, shear=(0.02, 0.01)), "shear")):
        with pytest.raises(RunError, match=what):
            _sync_validation(changed, tmp_path / "v")
    _, fresh = _sync_validation(replace(cfg, seed=10), tmp_path / "v", overwrite=True)
    assert fresh.summary["resumed_parts"] == 0


@pytest.mark.needs_shared_data
def test_members_of_a_range_share_a_task_and_one_rendering(monkeypatch):
    from mcalflow.pipeline.graph import InputPlan, Layout, design_tasks, task_parts
    from mcalflow.sims import render
    from mcalflow.sims.stream import clear_model_cache, design_sources

    cfg = SimConfig(kind="bdk", n=7, seed=2, paired=True, negate_noise=True)
    sources = design_sources(cfg)
    assert [s.name for s in sources] == ["plus", "minus", "plus_neg", "minus_neg"]
    assert [s.half for s in sources] == ["plus", "minus", "plus", "minus"]
    inputs = [InputPlan(s.name, len(s), s.fingerprint(), s.half, s) for s in sources]
    tasks = design_tasks(inputs, batch_size=3)
    layout = Layout("cat", 3, "key")
    assert [[(p.input, p.start) for p in task_parts(t, layout)] for t in tasks] == [
        [(name, start) for name in ("plus", "minus", "plus_neg", "minus_neg")]
        for start in (0, 3, 6)]
    assert len(design_tasks(inputs, batch_size=1, max_tasks=3)) == 3  # 7 ranges, <= 3 tasks

    plus, minus, plus_neg = sources[:3]
    clear_model_cache()
    expected = {s.name: s.read_batch(3, 6) for s in (plus, plus_neg)}
    clear_model_cache()
    calls = []
    original = render.render_noiseless
    monkeypatch.setattr(render, "render_noiseless",
                        lambda *a, **k: calls.append(1) or original(*a, **k))
    got = {s.name: s.read_batch(3, 6) for s in (plus, minus, plus_neg)}
    assert len(calls) == 2 * 3  # plus and minus rendered; plus_neg reused plus's images
    for name in expected:
        for field in ("image", "noise", "weight", "bmask", "psf", "row0", "col0", "patch"):
            np.testing.assert_array_equal(getattr(got[name], field),
                                          getattr(expected[name], field), err_msg=field)
    np.testing.assert_array_equal(got["plus_neg"].noise, -got["plus"].noise)
    np.testing.assert_array_equal(got["plus"].patch, np.arange(3, 6))  # patch = id // 1
    np.testing.assert_array_equal(got["plus"].patch, got["minus"].patch)


def test_toy_design_streams_rows_and_pairs_halves(tmp_path):
    from mcalflow.pipeline.validate import run_validation, streamed_spec
    from mcalflow.sims.stream import ToyDesign
    from mcalflow.sims.toy import toy_catalog

    design = ToyDesign(n=20_000, seed=4, shear=(0.04, 0.0), rotate=True)
    spec = streamed_spec(design, str(tmp_path / "toy"), cuts=("flags == 0",), npatch=20,
                         batch_size=5000)
    with dask.config.set(scheduler="synchronous"):
        plan, result = run_validation(spec, progress=False)
    assert plan.halves == {"plus": "plus", "minus": "minus", "plus_rot": "plus",
                           "minus_rot": "minus"}
    assert result.summary["objects"] == 4 * 20_000
    # a part holds exactly the toy model's rows of its range
    part = pq.read_table(tmp_path / "toy" / "catalog" / "minus_rot-0000005000.parquet")
    ref = toy_catalog(4, 5000, (-0.04, 0.0), rotate=True, start=5000)
    np.testing.assert_array_equal(part.column("e1_1p").to_numpy(), ref.column("e1_1p").to_numpy())
    mc = result.summary["mc_selection_corrected"][0]
    # the toy's m is alpha g^2 ~ 1.6e-3 at g = 0.04 (paper: alpha ~ 1), noise cancelled in pairs
    assert 0 < mc["m"] < 4e-3 and mc["m_err"] < 1e-3, mc
