"""The Dask pipeline: rows in = rows out, determinism, resume, schedulers, bad input."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import dask
import numpy as np
import pyarrow.parquet as pq
import pytest

from mcalflow import flags as F
from mcalflow.config import MetacalConfig
from mcalflow.io import MEDSError, list_parts, read_catalog, write_meds
from mcalflow.pipeline import RunSpec, run_survey, summarize_catalog
from mcalflow.pipeline.cluster import dask_client
from mcalflow.pipeline.graph import SumsSpec, plan_parts, run_part
from mcalflow.stamps import StampBatch
from mcalflow.stats.cuts import CutError
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import (
    assert_sums_allclose,
    assert_sums_equal,
    assert_tables_equal,
    exponential_batch,
)

N = 48
CUTS = ("flags == 0", "s2n > 10 & flags == 0")
MEASURE_COLUMNS = [f"{q}_{t}" for q in ("flags", "e1", "e2", "T", "s2n", "flux")
                   for t in ("noshear", "1p", "1m", "2p", "2m")] + ["id", "flags", "psf_T"]


@pytest.fixture(scope="module")
def meds_path(tmp_path_factory, noisy_exponentials) -> str:
    """A MEDS file of noisy exponentials with two bad objects (NaN stamp, zero weight)."""
    good = noisy_exponentials(N)
    image, weight = good.image.copy(), good.weight.copy()
    image[5] = np.nan
    weight[9] = 0.0
    batch = StampBatch.from_arrays(image, weight, good.psf, jacobian=good.jacobian,
                                   row0=good.row0, col0=good.col0, ids=good.ids,
                                   patch=np.arange(N) % 6)
    path = str(tmp_path_factory.mktemp("meds") / "survey.fits")
    write_meds(path, batch)
    return path


def _run(meds_path, out, batch_size=16, client=None, **kw) -> tuple[dict, ShearSums]:
    spec = RunSpec(inputs=[meds_path], out=str(out), config=MetacalConfig(seed=3),
                   cuts=CUTS, npatch=6, batch_size=batch_size, **kw)
    if client is None:
        with dask.config.set(scheduler="synchronous"):
            summary = run_survey(spec, progress=False).summary
    else:
        summary = run_survey(spec, client=client, progress=False).summary
    return summary, ShearSums.open(os.path.join(out, "sums.nc"))


def _catalog(out):
    return read_catalog(os.path.join(out, "catalog")).sort_by("id")


def test_rows_in_equal_rows_out_with_bad_objects(meds_path, tmp_path):
    summary, sums = _run(meds_path, tmp_path / "run")
    cat = _catalog(tmp_path / "run")
    assert cat.num_rows == N
    ids = cat.column("id").to_numpy()
    assert len(np.unique(ids)) == N
    flags = cat.column("flags").to_numpy()
    order = np.argsort(ids)
    assert flags[order][5] & F.BAD_IMAGE
    assert flags[order][9] & F.NO_GOOD_PIXELS
    assert summary["flag_counts"]["total"] == N
    assert os.path.getsize(summary["figure"]) > 10_000  # summary.png written
    assert summary["flag_counts"]["flagged"] >= 2
    assert int(sums.dataset["nobj"].sel(type="noshear").sum(["patch"]).values[0]) <= N - 2


def test_batch_size_and_workers_do_not_change_results(meds_path, tmp_path):
    _, s16 = _run(meds_path, tmp_path / "b16", batch_size=16)
    _, s48 = _run(meds_path, tmp_path / "b48", batch_size=48)
    with dask_client(workers=1, quiet=True) as client:
        _, s16_w1 = _run(meds_path, tmp_path / "w1", batch_size=16, client=client)
    with dask_client(workers=2, quiet=True) as client:
        _, s16_w2 = _run(meds_path, tmp_path / "w2", batch_size=16, client=client)
    ref = _catalog(tmp_path / "b16")
    for other in ("b48", "w1", "w2"):
        assert_tables_equal(_catalog(tmp_path / other), ref, MEASURE_COLUMNS)
    # the same partitioning reduces in the same order: sums bitwise identical
    assert_sums_equal(s16, s16_w1)
    assert_sums_equal(s16, s16_w2)
    # another partitioning adds the same numbers in another order: equal to rounding
    assert_sums_allclose(s16, s48, rtol=1e-12)


def test_resume_equals_uninterrupted(meds_path, tmp_path):
    _, full = _run(meds_path, tmp_path / "full")
    out = tmp_path / "resumed"
    catalog = str(out / "catalog")
    parts = plan_parts([meds_path], catalog, 16, config=MetacalConfig(seed=3))
    spec = SumsSpec(cuts=CUTS, npatch=6, step=0.01)
    run_part(parts[0], MetacalConfig(seed=3), spec)  # "stopped after 1 part"
    open(os.path.join(catalog, ".survey-0000000016.parquet.x.tmp"), "w").close()  # debris
    stamp = os.path.getmtime(parts[0].path)
    time.sleep(0.01)
    summary, resumed = _run(meds_path, out)
    assert summary["resumed_parts"] == 1
    assert os.path.getmtime(parts[0].path) == stamp  # skipped, not re-measured
    assert_sums_equal(full, resumed)
    assert_tables_equal(_catalog(out), _catalog(tmp_path / "full"))


def test_resume_refuses_a_different_configuration(meds_path, tmp_path):
    _run(meds_path, tmp_path / "run")
    spec = RunSpec(inputs=[meds_path], out=str(tmp_path / "run"), config=MetacalConfig(seed=4),
                   cuts=CUTS, npatch=6, batch_size=16)
    with pytest.raises(ValueError, match="different config"):
        run_survey(spec, progress=False)


def test_a_different_batch_size_is_refused_with_the_option_that_resumes(meds_path, tmp_path):
    """A run begun at another batch size (e.g. before the default changed) names the
    option that resumes it, and following the advice does."""
    first, _ = _run(meds_path, tmp_path / "run", batch_size=16)
    with pytest.raises(ValueError, match="different batch_size .*pass --batch-size 16; or"):
        _run(meds_path, tmp_path / "run", batch_size=32)
    again, _ = _run(meds_path, tmp_path / "run", batch_size=16)
    assert again["resumed_parts"] == again["parts"] == first["parts"]


def test_resume_refuses_parts_of_another_numerics_version(meds_path, tmp_path, monkeypatch):
    """Parts measured by an mcalflow whose numbers differ are never mixed with new ones:
    resuming is refused, and summarize reads the run with the version it recorded."""
    import json

    import mcalflow.pipeline.plan as plan_module
    import mcalflow.pipeline.spec as spec_module
    from mcalflow.measurement import NUMERICS_VERSION
    from mcalflow.pipeline.graph import config_key

    out = tmp_path / "run"
    with monkeypatch.context() as old_code:  # the run as an older version made it
        old_code.setattr(spec_module, "NUMERICS_VERSION", NUMERICS_VERSION - 1)
        old_code.setattr(plan_module, "config_key",
                         lambda c: config_key(c, NUMERICS_VERSION - 1))
        _, sums = _run(meds_path, out)
    assert config_key(MetacalConfig(seed=3), NUMERICS_VERSION - 1) != config_key(
        MetacalConfig(seed=3))
    again, _ = summarize_catalog(str(out), CUTS)
    assert_sums_equal(sums, again)
    with pytest.raises(ValueError, match=f"numerics version {NUMERICS_VERSION - 1};"):
        _run(meds_path, out)
    run = json.loads((out / "run.json").read_text())
    del run["numerics"]
    (out / "run.json").write_text(json.dumps(run))
    with pytest.raises(ValueError, match="before numerics versions"):
        _run(meds_path, out)


def test_summarize_new_cut_without_remeasuring(meds_path, tmp_path):
    _, sums = _run(meds_path, tmp_path / "run")
    again, _ = summarize_catalog(str(tmp_path / "run"), CUTS)
    assert_sums_allclose(sums, again, rtol=1e-12)
    s2n = _catalog(tmp_path / "run").column("s2n_noshear").to_numpy()
    median = float(np.nanmedian(s2n))
    new, _ = summarize_catalog(str(tmp_path / "run"), [f"s2n > {median} & flags == 0"])
    n_new = new.dataset["nobj"].sel(type="noshear").sum().item()
    n_old = sums.dataset["nobj"].sel(type="noshear", cut=CUTS[1]).sum().item()
    assert 0 < n_new < n_old
    os.remove(list_parts(tmp_path / "run" / "catalog")[0])
    with pytest.raises(RuntimeError, match="parts are complete"):
        summarize_catalog(str(tmp_path / "run"), CUTS)
    # a missing part file is found from the names, before any part is read
    import mcalflow.pipeline.run as run_module

    def no_reading(*args, **kwargs):
        raise AssertionError("parts were read")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(run_module, "compute", no_reading)
        with pytest.raises(RuntimeError, match="--partial"):
            summarize_catalog(str(tmp_path / "run"), CUTS)
    # --partial sums the parts that are there: all objects but those of the removed part
    part, _ = summarize_catalog(str(tmp_path / "run"), CUTS, partial=True)
    n_part = part.dataset["nobj"].sel(type="noshear", cut=CUTS[1]).sum().item()
    assert 0 < n_part < n_old


def test_bad_inputs_fail_before_work(meds_path, tmp_path):
    out = tmp_path / "bad"
    with pytest.raises(FileNotFoundError, match="missing.fits"):
        _run(str(tmp_path / "missing.fits"), out)
    truncated = tmp_path / "truncated.fits"
    data = open(meds_path, "rb").read()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(MEDSError, match="truncated"):
        _run(str(truncated), out)
    no_psf = tmp_path / "nopsf.fits"
    _copy_without_psf(meds_path, no_psf)
    with pytest.raises(MEDSError, match="psf"):
        _run(str(no_psf), out)
    with pytest.raises(CutError, match="import"):
        RunSpec(inputs=[meds_path], out=str(out), cuts=("__import__('os')",))
    assert not os.path.exists(out / "catalog") or not os.listdir(out / "catalog")


def _copy_without_psf(src, dst):
    import fitsio

    with fitsio.FITS(src) as f, fitsio.FITS(str(dst), "rw", clobber=True) as g:
        for hdu in f[1:]:
            name = hdu.get_extname()
            if name == "psf":
                continue
            g.write(hdu.read(), extname=name)


def test_cli_against_a_real_scheduler_matches_local(meds_path, tmp_path):
    """`dask scheduler` + two `dask worker` processes on 127.0.0.1, driven by --scheduler."""
    dask_bin = shutil.which("dask", path=os.path.dirname(sys.executable))
    if dask_bin is None:
        pytest.skip("the dask command-line tool is not installed")
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([dask_bin, "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(300):
            if sched_file.exists() and sched_file.stat().st_size > 0:
                break
            time.sleep(0.1)
        import json

        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(
                [dask_bin, "worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address) as client:
            client.wait_for_workers(2, timeout=60)
        from mcalflow.cli import main

        args = [meds_path, "--out", str(tmp_path / "remote"), "--scheduler", address,
                "--batch-size", "16", "--npatch", "6", "--seed", "3", "--no-progress"]
        for c in CUTS:
            args += ["--cut", c]
        assert main(["run", *args]) == 0
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
    _, local = _run(meds_path, tmp_path / "local")
    remote = ShearSums.open(tmp_path / "remote" / "sums.nc")
    assert_sums_equal(local, remote)
    assert pq.read_metadata(list_parts(tmp_path / "remote" / "catalog")[0]).num_rows == 16


def test_sky_patches_for_inputs_without_groups(tmp_path):
    """No patch column: patches come from (ra, dec), the same for any partitioning."""
    good = exponential_batch(24, (0.0, 0.0), noise=5.0, seed=8, ring=False)
    rng = np.random.default_rng(0)
    batch = StampBatch.from_arrays(good.image, good.weight, good.psf, jacobian=good.jacobian,
                                   row0=good.row0, col0=good.col0, ids=good.ids,
                                   ra=rng.uniform(10, 12, 24), dec=rng.uniform(-1, 1, 24))
    path = str(tmp_path / "sky.fits")
    write_meds(path, batch)
    _run(path, tmp_path / "a", batch_size=8)
    _run(path, tmp_path / "b", batch_size=24)
    pa_, pb = (_catalog(tmp_path / d).column("patch").to_numpy() for d in ("a", "b"))
    np.testing.assert_array_equal(pa_, pb)
    assert pa_.min() >= 0 and pa_.max() < 6 and len(np.unique(pa_)) >= 4


@pytest.mark.needs_shared_data
def test_paired_simulation_through_the_cli(tmp_path, capsys):
    """`mcalflow run SIMDIR --paired` pairs the sims' members by sim.json and prints m, c."""
    from mcalflow.cli import main
    from mcalflow.sims.config import SimConfig
    from mcalflow.sims.runner import run_sim

    cfg = SimConfig(kind="bdk", n=6, seed=2, shear=(0.02, 0.0), paired=True,
                    negate_noise=True, rotate=True, bad_pixels=0.5)
    desc = run_sim(cfg, tmp_path / "sim", progress=False)
    (tmp_path / "run.yaml").write_text("npatch: 3\nbatch_size: 5\nseed: 7\n"
                                      "cuts: ['flags == 0', 's2n > 5 & flags == 0']\n")
    code = main(["run", str(tmp_path / "sim"), "--paired", "--out", str(tmp_path / "run"),
                 "--workers", "1", "--config", str(tmp_path / "run.yaml"), "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "m and c, with selection correction" in out and "WITHOUT" in out
    import json

    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["objects"] == 6 * len(desc.members) == 48
    assert {r["cut"] for r in summary["mc_selection_corrected"]} == {"flags == 0",
                                                                    "s2n > 5 & flags == 0"}
    cat = read_catalog(tmp_path / "run" / "catalog")
    assert cat.num_rows == 48
    assert np.any(cat.column("mfrac").to_numpy() > 0)  # the bad pixels were replaced
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["config"]["seed"] == 7 and run["npatch"] == 3
    halves = set(run["halves"].values())
    assert halves == {"plus", "minus"}


def test_zarr_store_input_matches_meds(meds_path, tmp_path):
    """A Zarr stamp store of the same objects gives the same catalog as the MEDS file."""
    from mcalflow.io import MEDSFile, write_zarr

    src = MEDSFile(meds_path)
    write_zarr(str(tmp_path / "survey.zarr"), src.read_batch(0, len(src)))
    _, zsums = _run(str(tmp_path / "survey.zarr"), tmp_path / "z")
    _, msums = _run(meds_path, tmp_path / "m")
    assert_tables_equal(_catalog(tmp_path / "z"), _catalog(tmp_path / "m"))
    assert_sums_equal(zsums, msums)


def test_run_yaml_errors_are_clear(tmp_path):
    from mcalflow.pipeline import load_config

    bad = tmp_path / "run.yaml"
    bad.write_text("kernel: fitgauss\nkernal: gauss\n")
    with pytest.raises(ValueError, match="unknown metacal config keys \\(got \\['kernal'\\]"):
        load_config(str(bad), {})
    bad.write_text("estimator: ml\n")
    with pytest.raises(ValueError, match="unknown estimator \\(got 'ml'; allowed"):
        load_config(str(bad), {})
    good = tmp_path / "good.yaml"
    good.write_text("kernel: symmetrize\nnpatch: 7\ncuts: 's2n > 5'\n")
    cfg, run = load_config(str(good), {"seed": 9, "batch_size": None})
    assert (cfg.kernel, cfg.seed, run["npatch"], run["cuts"]) == ("symmetrize", 9, 7, ["s2n > 5"])


def test_local_workers_keep_freed_memory():
    """LocalCluster workers run with the malloc settings that avoid page-faulting every
    batch's temporaries in again (dask's nanny default trims at 64 KiB)."""
    from mcalflow.pipeline.cluster import WORKER_MALLOC_ENV

    with dask_client(workers=1, quiet=True) as client:
        env = client.run(lambda: {k: os.environ.get(k) for k in WORKER_MALLOC_ENV})
    (worker_env,) = env.values()
    assert worker_env == {k: str(v) for k, v in WORKER_MALLOC_ENV.items()}


def test_cluster_closes_in_the_background_while_outputs_are_written(meds_path, tmp_path):
    """run_survey hands the cluster back once measured (the CLI closes it in a thread
    while the figure is drawn); the outputs are written all the same."""
    import dask

    from mcalflow.pipeline.cluster import StartingClient

    calls = []
    with StartingClient(workers=1, quiet=True) as starting:
        client = starting.result()

        def close():
            calls.append(os.path.exists(tmp_path / "run" / "sums.nc"))
            starting.close_in_background()
            # Dask's default scheduler is released before the outputs are written (xarray
            # asks for it), not whenever the closing thread gets there
            calls.append(dask.config.get("scheduler", None))

        spec = RunSpec(inputs=[meds_path], out=str(tmp_path / "run"), config=MetacalConfig(seed=3),
                       cuts=CUTS, npatch=6, batch_size=16)
        result = run_survey(spec, client=client, progress=False, after_measuring=close)
    assert calls == [False, None]  # called once, before the outputs
    assert client.status == "closed"
    assert_sums_equal(result.sums, ShearSums.open(tmp_path / "run" / "sums.nc"))
    assert os.path.exists(tmp_path / "run" / "summary.png")


def test_local_cluster_slows_dask_housekeeping(monkeypatch):
    """The workers run without the statistical profiler and with slow ticks (19% of a
    core idle otherwise), unless the user's Dask configuration says otherwise."""
    import dask

    from mcalflow.pipeline.cluster import HOUSEKEEPING, housekeeping_config

    with dask_client(workers=1, quiet=True) as client:
        (seen,) = client.run(lambda: {k: dask.config.get(k) for k in HOUSEKEEPING}).values()
        ticks = client.run_on_scheduler(lambda dask_scheduler: dask_scheduler._tick_interval)
    assert seen == HOUSEKEEPING and HOUSEKEEPING["distributed.worker.profile.enabled"] is False
    assert ticks == 1.0  # seconds: the scheduler's event loop was made with it too
    with dask.config.set({"distributed.admin.tick.interval": "50ms"}):
        assert set(housekeeping_config()) == set(HOUSEKEEPING) - {"distributed.admin.tick.interval"}
        with dask_client(workers=1, quiet=True) as client:
            (seen,) = client.run(lambda: {k: dask.config.get(k) for k in HOUSEKEEPING}).values()
    assert seen["distributed.admin.tick.interval"] == "50ms"
    assert seen["distributed.worker.profile.enabled"] is False
    # a variable that asks for the default (to profile a run) counts as asked
    monkeypatch.setenv("DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED", "True")
    assert "distributed.worker.profile.enabled" not in housekeeping_config()
