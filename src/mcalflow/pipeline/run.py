"""Run a survey on Dask, and re-summarise a finished one with new cuts.

Outputs in ``DIR``: ``catalog/*.parquet`` (one part per range; a resumed run sums the
parts already there), ``sums.nc`` (the reduced ShearSums), ``summary.json``,
``summary.png`` and ``run.json`` (:mod:`mcalflow.pipeline.spec`). The driver plans
(:mod:`mcalflow.pipeline.plan`), then only adds sums: it never reads catalog rows.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from mcalflow.errors import RunIncompleteError
from mcalflow.pipeline.graph import SumsSpec, build_graph, compute, plan_tasks
from mcalflow.pipeline.live import compute_live
from mcalflow.pipeline.lock import run_lock
from mcalflow.pipeline.plan import RunPlan, plan_run
from mcalflow.pipeline.report import summarize_sums, write_outputs
from mcalflow.pipeline.spec import RunSpec, load_run, run_inputs, run_layout
from mcalflow.pipeline.warmup import warm_kernels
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
               plan: RunPlan | None = None) -> RunResult:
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

    Returns
    -------
    RunResult
    """
    with run_lock(spec.out):
        return _run_locked(spec, plan or plan_run(spec), client, progress)


def _run_locked(spec: RunSpec, plan: RunPlan, client, progress: bool) -> RunResult:
    sums_spec = SumsSpec(cuts=tuple(spec.cuts), npatch=spec.npatch, step=spec.config.step,
                         centers=plan.centers)
    n_obj = plan.n_objects
    print(f"mcalflow run: {len(plan.inputs)} inputs, {n_obj} objects, {plan.n_parts} parts in "
          f"{len(plan.tasks)} tasks (finished parts are skipped); jackknife: {plan.patches}",
          flush=True)

    warm = 0.0
    if client is not None:  # workers load what the driver compiled instead of all compiling
        first = plan.inputs[0]
        warm = warm_kernels(first.path, spec.config, source=first.source, quiet=not progress)
    t0 = time.perf_counter()
    # per-task totals land in DIR/progress.npz as they come (mcalflow.pipeline.live)
    totals = compute_live(plan, spec.config, sums_spec, spec.out, client, progress)
    elapsed = time.perf_counter() - t0
    summary = summarize_sums(totals.sums, plan.shear)
    counts = totals.report.count_parts()
    summary.update(
        objects=n_obj, parts=counts["parts"], resumed_parts=counts["resumed_parts"],
        seconds=elapsed, objects_per_second=(n_obj / elapsed) if elapsed > 0 else None,
        warmup_seconds=warm, patches=plan.patches,
    )
    write_outputs(spec.out, totals.sums, totals.report, summary, plan.shear)
    return RunResult(totals.sums, totals.report, summary)


def summarize_catalog(out: str, cuts, npatch: int | None = None, client=None,
                      progress: bool = False) -> tuple[ShearSums, tuple | None]:
    """ShearSums for new cuts from a run's catalog, without re-measuring.

    A reduction over the Parquet parts where the graph runs (``client``, or the default
    scheduler): each task reads the columns the cuts need from its parts and sums them;
    the driver only adds sums. Each part's half comes from the input it was measured
    from.

    Returns
    -------
    ShearSums, tuple or None
        The sums and the true shear of a paired run.

    Raises
    ------
    RuntimeError
        When some parts are missing or incomplete.
    """
    run = load_run(out)
    check_cuts(list(cuts))
    layout = run_layout(out, run)
    tasks = plan_tasks(run_inputs(run), layout.batch_size)
    spec = SumsSpec(cuts=tuple(cuts), npatch=npatch or run["npatch"], step=run["config"]["step"])
    totals = compute(build_graph(tasks, layout, None, spec), client, progress)
    counts = totals.report.count_parts()
    if counts["missing_parts"]:
        total = counts["parts"] + counts["missing_parts"]
        raise RunIncompleteError(f"{out}: only {counts['parts']} of {total} parts are complete; "
                           "re-run `mcalflow run` to finish before summarising")
    shear = tuple(run["shear"]) if run.get("shear") else None
    return totals.sums, shear
