"""Survey scale: a driver that reads no rows, a bounded graph, distributed summarize."""

from __future__ import annotations

import os

import dask
import numpy as np
import pyarrow.dataset
import pyarrow.parquet
import pytest

import mcalflow.io.catalog
from mcalflow.cli import main
from mcalflow.config import MetacalConfig
from mcalflow.io import list_parts, read_catalog, write_meds
from mcalflow.pipeline import RunSpec, plan_run, run_survey, summarize_catalog
from mcalflow.pipeline.cluster import dask_client
from mcalflow.pipeline.graph import (
    MAX_TASKS,
    MIN_TASKS,
    TASK_OBJECTS,
    InputPlan,
    Layout,
    SumsSpec,
    plan_tasks,
    task_parts,
    task_size,
)
from mcalflow.stamps import StampBatch
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import assert_tables_equal

N = 40
CUTS = ("flags == 0", "s2n > 10 & flags == 0")


@pytest.fixture(scope="module")
def meds_path(tmp_path_factory, noisy_exponentials) -> str:
    good = noisy_exponentials(N)
    image = good.image.copy()
    image[3] = np.nan  # one flagged object, so flag counts are not all zero
    batch = StampBatch.from_arrays(image, good.weight, good.psf, ids=good.ids,
                                   patch=np.arange(N) % 5)
    path = str(tmp_path_factory.mktemp("meds") / "scale.fits")
    write_meds(path, batch)
    return path


def _spec(path, out, **kw) -> RunSpec:
    return RunSpec(inputs=[path], out=str(out), config=MetacalConfig(seed=3), cuts=CUTS,
                   npatch=5, batch_size=kw.pop("batch_size", 8), **kw)


def _sync(spec, **kw):
    with dask.config.set(scheduler="synchronous"):
        return run_survey(spec, progress=False, **kw)


def _catalog(out):
    return read_catalog(os.path.join(out, "catalog")).sort_by("id")


def test_plan_tasks_cover_every_part_once_in_order():
    rng = np.random.default_rng(1)
    inputs = [InputPlan(f"in{i}.fits", int(n), {"size": 0, "mtime_ns": 0, "hash": str(i)})
              for i, n in enumerate(rng.integers(1, 60, 30))]
    layout = Layout("cat", 7, "key")
    every = [p for inp in inputs for p in layout.parts(inp)]
    for max_tasks in (1, 3, 17, 10_000):
        tasks = plan_tasks(inputs, 7, max_tasks)
        assert len(tasks) <= max_tasks
        got = [p for t in tasks for p in task_parts(t, layout)]
        assert [(p.input, p.start, p.stop, p.token) for p in got] == \
            [(p.input, p.start, p.stop, p.token) for p in every]
        sizes = [len(task_parts(t, layout)) for t in tasks]
        assert all(s == sizes[0] for s in sizes[:-1]) and sizes[-1] <= sizes[0]


def test_tasks_hold_enough_objects_and_small_runs_still_spread():
    """Tasks of many small parts are filled to TASK_OBJECTS objects (the per-task cost of
    the driver and the event loops stays small), yet a run keeps MIN_TASKS tasks when it
    has that many parts, and never more than max_tasks."""
    fp = {"size": 0, "mtime_ns": 0, "hash": "x"}
    for batch, n_inputs, n in ((100, 40, 5_000), (500, 3, 70_000), (100, 2, 1_000),
                               (7, 1, 20_000), (3_000, 5, 100_000)):
        inputs = [InputPlan(f"in{i}", n, fp) for i in range(n_inputs)]
        layout = Layout("cat", batch, "key")
        n_parts = n_inputs * -(-n // batch)
        for max_tasks in (MAX_TASKS, 50):
            tasks = plan_tasks(inputs, batch, max_tasks)
            sizes = [task_size(t, batch) for t in tasks]
            assert sizes == [len(task_parts(t, layout)) for t in tasks]
            assert len(tasks) <= max_tasks and sum(sizes) == n_parts
            per = sizes[0]
            assert all(s == per for s in sizes[:-1]) and sizes[-1] <= per
            if n_parts >= MIN_TASKS and max_tasks >= MIN_TASKS:
                assert len(tasks) >= MIN_TASKS
            # full tasks, or one part more per task would leave too few tasks
            assert (per * batch >= TASK_OBJECTS or -(-n_parts // (per + 1)) < MIN_TASKS
                    or n_parts < MIN_TASKS and per == 1)
            if per > 1:  # filled no further than needed (or than max_tasks asks)
                assert (per - 1) * batch < TASK_OBJECTS or -(-n_parts // (per - 1)) > max_tasks


def test_a_paired_design_is_cut_range_by_range():
    """Every task of a design's members holds the same objects of each member, so the
    tasks finished at any moment (the live dashboard's sums) pair the halves; tiles of a
    survey (unequal lengths, or unpaired) stay input by input."""
    fp = {"size": 0, "mtime_ns": 0, "hash": "x"}
    members = [InputPlan(name, 23, fp, half) for name, half in
               (("plus", "plus"), ("minus", "minus"), ("plus_neg", "plus"),
                ("minus_neg", "minus"))]
    layout = Layout("cat", 5, "key")
    every = {(p.input, p.start) for inp in members for p in layout.parts(inp)}
    for max_tasks in (1, 2, 4096):
        tasks = plan_tasks(members, 5, max_tasks)
        assert len(tasks) <= max_tasks
        got = [(p.input, p.start) for t in tasks for p in task_parts(t, layout)]
        assert sorted(got) == sorted(every) and len(got) == len(every)
        for t in tasks:
            by_member = {}
            for p in task_parts(t, layout):
                by_member.setdefault(p.input, []).append(p.start)
            assert len(by_member) == 4 and len({tuple(v) for v in by_member.values()}) == 1
    assert len(plan_tasks(members, 5)) == 5  # 5 ranges of 4 parts
    unequal = [members[0], InputPlan("minus", 22, fp, "minus")]
    unpaired = [InputPlan(m.path, m.n, fp) for m in members]
    for inputs in (unequal, unpaired):
        order = [p.input for t in plan_tasks(inputs, 5) for p in task_parts(t, layout)]
        assert order == sorted(order, key=[m.path for m in inputs].index)


def test_bounded_graph_equals_the_per_part_graph(meds_path, tmp_path):
    per_part = _sync(_spec(meds_path, tmp_path / "a"))
    spec = _spec(meds_path, tmp_path / "b")
    plan = plan_run(spec, max_tasks=2)
    assert len(plan.tasks) == 2 and plan.n_parts == 5
    bounded = _sync(spec, plan=plan)
    assert_tables_equal(_catalog(tmp_path / "a"), _catalog(tmp_path / "b"))
    for name, var in per_part.sums.dataset.data_vars.items():
        np.testing.assert_allclose(var.values, bounded.sums.dataset[name].values, rtol=1e-12,
                                   atol=1e-12, err_msg=name)
    assert per_part.summary["flag_counts"] == bounded.summary["flag_counts"]
    assert bounded.summary["parts"] == 5


def test_run_returns_the_sums_it_wrote(meds_path, tmp_path):
    result = _sync(_spec(meds_path, tmp_path / "r"))
    assert result.sums == ShearSums.open(tmp_path / "r" / "sums.nc")
    assert result.summary["flag_counts"]["total"] == N
    assert result.summary["flag_counts"]["BAD_IMAGE"] == 1
    assert result.report.dataset["patch_count"].values.tolist() == [N // 5] * 5


def test_distributed_summarize_equals_a_sequential_sum(meds_path, tmp_path):
    out = tmp_path / "run"
    _sync(_spec(meds_path, out))
    cuts = ["s2n > 20 & flags == 0", "T_ratio > 1.2 & flags == 0"]
    # the reference: every part read here and added in order, as summarize used to do
    spec = SumsSpec(cuts=tuple(cuts), npatch=5, step=0.01)
    ref = None
    for p in list_parts(out / "catalog"):
        s = spec.sums(read_catalog([p], columns=spec.columns()), None)
        ref = s if ref is None else ref + s
    with dask_client(workers=2, quiet=True) as client:
        got, _ = summarize_catalog(str(out), cuts, client=client)
    for name, var in ref.dataset.data_vars.items():
        np.testing.assert_allclose(var.values, got.dataset[name].values, rtol=1e-12,
                                   atol=1e-12, err_msg=name)


def test_driver_reads_no_catalog_rows(meds_path, tmp_path, monkeypatch):
    """The summary, flag counts and figure come from sums: with every row reader broken
    in the driver process (workers are other processes), the run and summarize work."""
    def refuse(*args, **kwargs):
        raise AssertionError("the driver read catalog rows")

    with dask_client(workers=1, quiet=True) as client:
        for module, name in ((mcalflow.io.catalog, "read_catalog"),
                             (pyarrow.parquet, "read_table"), (pyarrow.parquet, "ParquetFile"),
                             (pyarrow.parquet, "read_metadata"), (pyarrow.dataset, "dataset")):
            monkeypatch.setattr(module, name, refuse)
        import mcalflow.pipeline.graph as graph

        monkeypatch.setattr(graph, "read_catalog", refuse)
        result = run_survey(_spec(meds_path, tmp_path / "run"), client=client, progress=False)
        again = run_survey(_spec(meds_path, tmp_path / "run"), client=client, progress=False)
        sums, _ = summarize_catalog(str(tmp_path / "run"), ["s2n > 5"], client=client)
    assert result.summary["flag_counts"]["total"] == N
    assert os.path.getsize(result.summary["figure"]) > 10_000
    assert again.summary["resumed_parts"] == result.summary["parts"] == 5
    assert sums.cuts == ["s2n > 5"]


def test_dry_run_plans_without_writing(meds_path, tmp_path, capsys):
    out = tmp_path / "dry"
    assert main(["run", meds_path, "--out", str(out), "--dry-run", "--batch-size", "8"]) == 0
    text = capsys.readouterr().out
    assert f"objects  {N}" in text and "parts    5" in text and "estimate" in text
    assert not out.exists()


def test_layouts_are_checked_on_the_workers_not_the_driver(meds_path, tmp_path, monkeypatch):
    """The driver reads headers only; each layout is checked once, where the graph runs
    (here a worker process, where the broken driver-side check does not reach), and the
    plan's readers come back checked, with the same results as a driver-side check."""
    import mcalflow.io.meds as meds

    def refuse(*args, **kwargs):
        raise AssertionError("the driver checked a MEDS layout")

    _sync(_spec(meds_path, tmp_path / "ref"))
    want = _catalog(tmp_path / "ref")
    monkeypatch.setattr(meds, "_check_file_geometry", refuse)
    with dask_client(workers=1, quiet=True) as client:
        plan = plan_run(_spec(meds_path, tmp_path / "run"), client=client)
        assert all(inp.source.layout_checked for inp in plan.inputs)
        run_survey(_spec(meds_path, tmp_path / "run"), client=client, progress=False, plan=plan)
    assert_tables_equal(_catalog(tmp_path / "run"), want)
    with pytest.raises(AssertionError, match="driver checked"):  # the patch is in force here
        plan_run(_spec(meds_path, tmp_path / "sync"))


def test_bad_layout_found_on_a_worker_is_one_error_line(meds_path, tmp_path, capsys):
    """A file whose box_size disagrees with its pixels everywhere passes the header read
    and is refused by the layout check on the cluster: one error line, nothing written."""
    import shutil

    from meds_corrupt import set_column

    bad = tmp_path / "bad.fits"
    shutil.copy(meds_path, bad)
    set_column(bad, "box_size", 20)
    out = tmp_path / "out"
    assert main(["run", str(bad), "--out", str(out), "--workers", "1", "--no-progress",
                 "--batch-size", "8"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"mcalflow run: error: {bad}: ")
    assert not (out / "run.json").exists() and not (out / "catalog").exists()


def test_mcalflow_run_in_a_fresh_process(meds_path, tmp_path):
    """The command as users type it, in a new interpreter (nothing imported beforehand):
    the cluster starts in a thread while the driver works, which must not race imports."""
    import subprocess
    import sys

    out = tmp_path / "fresh"
    proc = subprocess.run([sys.executable, "-m", "mcalflow.cli", "run", meds_path, "--out",
                           str(out), "--workers", "2", "--no-progress", "--batch-size", "8"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "dask: 2 workers, dashboard http://127.0.0.1:" in proc.stdout
    assert (out / "summary.json").exists() and len(list_parts(str(out / "catalog"))) == 5
