"""Run surveys on Dask: plan once, measure parts, reduce sums, report from sums.

Modules, one job each: :mod:`~mcalflow.pipeline.spec` (RunSpec, run.yaml, run.json),
:mod:`~mcalflow.pipeline.plan` (inputs, fingerprints, parts, patches),
:mod:`~mcalflow.pipeline.graph` (the Dask graph), :mod:`~mcalflow.pipeline.run`
(run and summarize), :mod:`~mcalflow.pipeline.live` (progress while it runs),
:mod:`~mcalflow.pipeline.report` (summary, table, figure),
:mod:`~mcalflow.pipeline.cluster`, :mod:`~mcalflow.pipeline.lock`,
:mod:`~mcalflow.pipeline.warmup`.

Names are imported lazily (as in :mod:`mcalflow`), so ``mcalflow run`` can start its
cluster from :mod:`~mcalflow.pipeline.cluster` before it pays ~1 s for the imports of
the graph (numba kernels, xarray, pyarrow).
"""

from __future__ import annotations

from mcalflow._lazy import lazy_getattr

__all__ = ["RunPlan", "RunResult", "RunSpec", "format_summary", "load_config", "load_run",
           "plan_run", "run_survey", "summarize_catalog", "summarize_sums"]

_WHERE = {
    "RunPlan": "mcalflow.pipeline.plan",
    "plan_run": "mcalflow.pipeline.plan",
    "format_summary": "mcalflow.pipeline.report",
    "summarize_sums": "mcalflow.pipeline.report",
    "RunResult": "mcalflow.pipeline.run",
    "run_survey": "mcalflow.pipeline.run",
    "summarize_catalog": "mcalflow.pipeline.run",
    "RunSpec": "mcalflow.pipeline.spec",
    "load_config": "mcalflow.pipeline.spec",
    "load_run": "mcalflow.pipeline.spec",
}


__getattr__ = lazy_getattr(__name__, _WHERE)
