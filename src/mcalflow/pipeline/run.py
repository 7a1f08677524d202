"""Run a survey on Dask, and re-summarise a finished one with new cuts.

Outputs in ``DIR``: ``catalog/*.parquet`` (one part per range; a resumed run sums the
parts already there), ``sums.nc`` (the reduced ShearSums), ``summary.json``,
``summary.png`` and ``run.json`` (:mod:`mcalflow.pipeline.spec`). The driver plans
(:mod:`mcalflow.pipeline.plan`), then only adds sums: it never reads catalog rows.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

from mcalflow.errors import RunIncompleteError
from mcalflow.io.catalog import PART_SUFFIX
from mcalflow.pipeline.graph import SumsSpec, build_graph, compute, plan_tasks
from mcalflow.pipeline.live import compute_live
from mcalflow.pipeline.lock import run_lock
from mcalflow.pipeline.plan import RunPlan, plan_run
from mcalflow.pipeline.report import prefetch_figure_modules, summarize_sums, write_outputs
from mcalflow.pipeline.spec import RunSpec, load_run, run_inputs, run_layout
from mcalflow.stats.cuts import check_cuts
from mcalflow.stats.report import RunReport
from mcalflow.stats.sums import ShearSums


@dataclass(frozen=True, eq=False)
class RunResult:
    """What :func:`run_survey` returns.

    Attributes
    ----------
    sums : ShearSums
        The reduced shear sums (also in ``sums.nc``).
    report : RunReport
        Flag counts and histograms.
    summary : dict
        As written to ``summary.json``.
    """

    sums: ShearSums
    report: RunReport
    summary: dict


def run_survey(spec: RunSpec, client=None, progress: bool = True,
               plan: RunPlan | None = None,
               after_measuring: Callable[[], None] | None = None,
               warm: bool = True) -> RunResult:
    """Measure a survey and write catalog, sums and summary.

    Holds the run directory's lock (:func:`mcalflow.pipeline.lock.run_lock`) throughout.

    Parameters
    ----------
    spec : RunSpec
    client : distributed.Client, optional
        Where to compute; None uses the current default scheduler (e.g. in tests,
        ``dask.config.set(scheduler="sync")``).
    progress : bool
        Show a progress bar.
    plan : RunPlan, optional
        From :func:`plan_run` (made under the same lock); planned here when omitted.
    after_measuring : callable, optional
        Called once the totals are in, before the outputs are written: e.g. to start
        closing the cluster (:meth:`~mcalflow.pipeline.cluster.StartingClient.close_in_background`),
        which the outputs do not need.
    warm : bool
        With a ``client``, compile (or check) the kernels in this process first
        (:func:`~mcalflow.pipeline.warmup.warm_kernels`), so the workers load them
        instead of each compiling; False when the workers have them already (forked
        from a server that warmed them, :func:`~mcalflow.pipeline.cluster.start_worker_server`).

    Returns
    -------
    RunResult
    """
    with run_lock(spec.out):
        return _run_locked(spec, plan or plan_run(spec), client, progress, after_measuring,
                           warm)


def _run_locked(spec: RunSpec, plan: RunPlan, client, progress: bool,
                after_measuring: Callable[[], None] | None = None,
                warm: bool = True) -> RunResult:
    sums_spec = SumsSpec(cuts=tuple(spec.cuts), npatch=spec.npatch, step=spec.config.step,
                         centers=plan.centers)
    n_obj = plan.n_objects
    print(f"mcalflow run: {len(plan.inputs)} inputs, {n_obj} objects, {plan.n_parts} parts in "
          f"{len(plan.tasks)} tasks (finished parts are skipped); jackknife: {plan.patches}",
          flush=True)

    warmup = 0.0
    if client is not None and warm:  # workers load what was compiled here, not each compiling
        from mcalflow.pipeline.warmup import warm_kernels  # numba and the kernels, ~0.25 s

        first = plan.inputs[0]
        warmup = warm_kernels(first.path, spec.config, source=first.source,
                              quiet=not progress)
    figure_modules = prefetch_figure_modules()  # while the workers measure
    t0 = time.perf_counter()
    # per-task totals land in DIR/progress.npz as they come (mcalflow.pipeline.live)
    totals = compute_live(plan, spec.config, sums_spec, spec.out, client, progress)
    elapsed = time.perf_counter() - t0
    if after_measuring is not None:
        after_measuring()
    summary = summarize_sums(totals.sums, plan.shear)
    counts = totals.report.count_parts()
    summary.update(
        objects=n_obj, parts=counts["parts"], resumed_parts=counts["resumed_parts"],
        seconds=elapsed, objects_per_second=(n_obj / elapsed) if elapsed > 0 else None,
        warmup_seconds=warmup, patches=plan.patches,
    )
    figure_modules.join()  # matplotlib is not for two threads at once
    write_outputs(spec.out, totals.sums, totals.report, summary, plan.shear)
    return RunResult(totals.sums, totals.report, summary)


def summarize_catalog(out: str, cuts, npatch: int | None = None, client=None,
                      progress: bool = False, partial: bool = False
                      ) -> tuple[ShearSums, tuple | None]:
    """ShearSums for new cuts from a run's catalog, without re-measuring.

    A reduction over the Parquet parts where the graph runs (``client``, or the default
    scheduler): each task reads the columns the cuts need from its parts and sums them;
    the driver only adds sums. Each part's half comes from the input it was measured
    from.

    Parameters
    ----------
    out : str
        Run directory.
    cuts : sequence of str
    npatch : int, optional
        Jackknife patches (default the run's).
    client : distributed.Client, optional
    progress : bool
    partial : bool
        Sum the complete parts of a run still in progress (or stopped) instead of
        refusing it. For a paired design, only the objects before :func:`complete_prefix`
        (the first range some member lacks), so that every galaxy counts in both halves.

    Returns
    -------
    ShearSums, tuple or None
        The sums and the true shear of a paired run.

    Raises
    ------
    RunIncompleteError
        When some parts are missing or incomplete (unless ``partial``); a part file that
        does not exist is found before any part is read.
    """
    run = load_run(out)
    check_cuts(list(cuts))
    layout = run_layout(out, run)
    inputs = run_inputs(run)
    if not partial:
        present, total = part_files(out)
        if present < total:
            raise RunIncompleteError(_incomplete(out, present, total))
    elif run.get("halves"):
        # a paired design: the members of a range are summed together or not at all (a
        # member without its partners adds its shape noise unpaired to one half)
        stop = complete_prefix(out)
        inputs = [replace(inp, n=min(inp.n, stop)) for inp in inputs]
    tasks = plan_tasks(inputs, layout.batch_size)
    spec = SumsSpec(cuts=tuple(cuts), npatch=npatch or run["npatch"], step=run["config"]["step"])
    totals = compute(build_graph(tasks, layout, None, spec), client, progress)
    counts = totals.report.count_parts()
    if counts["missing_parts"] and not partial:
        raise RunIncompleteError(_incomplete(out, counts["parts"],
                                             counts["parts"] + counts["missing_parts"]))
    shear = tuple(run["shear"]) if run.get("shear") else None
    return totals.sums, shear


def part_files(out: str) -> tuple[int, int]:
    """``(part files present, parts planned)`` of a run directory, from file names and
    run.json only (a present part may still be stale or corrupt: reading tells)."""
    run = load_run(out)
    layout = run_layout(out, run)
    total = sum(-(-inp.n // layout.batch_size) for inp in run_inputs(run))
    try:
        with os.scandir(layout.catalog_dir) as it:
            present = sum(1 for e in it if e.name.endswith(PART_SUFFIX))
    except FileNotFoundError:
        present = 0
    return present, total


def complete_prefix(out: str) -> int:
    """Objects ``0 .. k`` for which every input of a run has its part files: ``k`` is the
    start of the first range some input lacks (O(parts) file checks, no reading)."""
    run = load_run(out)
    layout = run_layout(out, run)
    stop = None
    for inp in run_inputs(run):
        start = 0
        for part in layout.parts(inp):
            if not os.path.exists(part.path):
                break
            start = part.stop
        stop = start if stop is None else min(stop, start)
    return stop or 0


def _incomplete(out: str, complete: int, total: int) -> str:
    return (f"{out}: only {complete} of {total} parts are complete; re-run `mcalflow run` "
            "(or `mcalflow validate`) to finish, or summarise what is there with --partial")
