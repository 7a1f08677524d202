"""Run surveys on Dask: plan once, measure parts, reduce sums, report from sums.

Modules, one job each: :mod:`~mcalflow.pipeline.spec` (RunSpec, run.yaml, run.json),
:mod:`~mcalflow.pipeline.plan` (inputs, fingerprints, parts, patches),
:mod:`~mcalflow.pipeline.graph` (the Dask graph), :mod:`~mcalflow.pipeline.run`
(run and summarize), :mod:`~mcalflow.pipeline.report` (summary, table, figure),
:mod:`~mcalflow.pipeline.cluster`, :mod:`~mcalflow.pipeline.lock`,
:mod:`~mcalflow.pipeline.warmup`.
"""

from mcalflow.pipeline.plan import RunPlan, plan_run
from mcalflow.pipeline.report import format_summary, summarize_sums
from mcalflow.pipeline.run import RunResult, run_survey, summarize_catalog
from mcalflow.pipeline.spec import RunSpec, load_config, load_run

__all__ = ["RunPlan", "RunResult", "RunSpec", "format_summary", "load_config", "load_run",
           "plan_run", "run_survey", "summarize_catalog", "summarize_sums"]
