"""``mcalflow validate bdk|rg|toy``: a paired simulation streamed through a run.

Every part renders its own objects inside the worker and measures them in the same task;
no image file is written. The inputs are the members of the design as streamed sources
(:mod:`mcalflow.sims.stream`): each carries its half (``plus`` / ``minus``) and the true
shear, so the planner pairs them as it pairs the members of a ``sim.json`` directory, and
the run is :func:`~mcalflow.pipeline.run.run_survey` with its parts, resume, sums,
summary, figure and m/c table.

Where the members of a galaxy land. Parts are per input, so object ``k`` of every member
is in part ``k // batch_size`` of that member: the same object range, and the same
jackknife patch (``patch = k // patch_size``, the sims' group index, carried by every
member). The estimates only need the patch (the leave-one-out sums remove all members of a
galaxy together) and the complete sums. The planner's tasks
(:func:`mcalflow.pipeline.graph.design_tasks`) also put part ``k`` of every member in
one task, in design order, so a worker renders the noiseless image of a galaxy once per
shear sign and rotation and reuses it for the negated-noise member (an exact reuse:
:data:`mcalflow.sims.stream.MODEL_CACHE_RANGES`).

Building the ``mcalflow`` parser imports this module for every sub-command, so the
pipeline's and the simulations' modules are imported inside the functions that use them.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from typing import TYPE_CHECKING

from mcalflow.errors import USER_ERRORS
from mcalflow.pipeline.cluster import (
    StartingClient,
    add_cluster_arguments,
    cluster_options,
    start_worker_server,
)
from mcalflow.pipeline.lock import run_lock
from mcalflow.registry import ENGINES
from mcalflow.sims.cli import design_arguments, sim_config

if TYPE_CHECKING:
    from mcalflow.pipeline.plan import OpenedInputs, RunPlan
    from mcalflow.pipeline.run import RunResult
    from mcalflow.pipeline.spec import RunSpec
    from mcalflow.sims.config import SimConfig
    from mcalflow.sims.stream import ToyDesign

#: the true shear of a validation when ``--shear`` is not given (paper section 5)
DEFAULT_SHEAR = (0.02, 0.0)


def register(sub) -> None:
    """Add the ``validate`` command group (``bdk``, ``rg``, ``toy``)."""
    val = sub.add_parser("validate", help="a paired simulation rendered inside the workers "
                                          "and measured in the same task: m and c")
    kinds = val.add_subparsers(dest="validate_kind", required=True)
    bdk = kinds.add_parser("bdk", help="bulge + disk + knots galaxies (paper section 5.1)")
    design_arguments(bdk, "bdk", shear_default=DEFAULT_SHEAR)
    rg = kinds.add_parser("rg", help="real COSMOS galaxies, aberrated PSFs (section 5.2)")
    design_arguments(rg, "rg", shear_default=DEFAULT_SHEAR)
    toy = kinds.add_parser("toy", help="the analytic toy model of section 9 (no pixels)")
    toy.add_argument("--n", type=int, required=True, help="number of objects")
    toy.add_argument("--shear", type=float, nargs=2, default=DEFAULT_SHEAR,
                     metavar=("G1", "G2"))
    toy.add_argument("--seed", type=int, default=0)
    toy.add_argument("--rotate", action="store_true", help="also the 90-degree rotated pairs")
    for p, kind in ((bdk, "bdk"), (rg, "rg"), (toy, "toy")):
        _run_arguments(p)
        p.set_defaults(func=_validate, kind=kind)


def _run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--config", help="run.yaml with metacal and run options")
    add_cluster_arguments(p)  # --workers | --scheduler | --cluster, --dashboard-address, --tls-*
    p.add_argument("--cut", action="append", dest="cuts", help="a cut (repeatable)")
    p.add_argument("--batch-size", type=int, dest="batch_size")
    p.add_argument("--npatch", type=int)
    p.add_argument("--engine", choices=ENGINES.names, help=ENGINES.help())
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--overwrite", action="store_true",
                   help="remove a previous run's catalog, sums and summary in --out first")


def streamed_spec(design: SimConfig | ToyDesign, out: str, **run) -> RunSpec:
    """The RunSpec of a streamed validation of ``design``.

    Parameters
    ----------
    design : SimConfig or ToyDesign
        A paired design (:class:`~mcalflow.sims.config.SimConfig` with ``paired=True``).
    out : str
        Run directory.
    **run
        Other :class:`~mcalflow.pipeline.spec.RunSpec` fields (config, cuts, npatch,
        batch_size, overwrite).
    """
    from mcalflow.pipeline.spec import RunSpec
    from mcalflow.sims.stream import ToyDesign, design_sources

    spec = RunSpec(inputs=design_sources(design), out=str(out), paired=True, **run)
    if isinstance(design, ToyDesign) and design.toy.step != spec.config.step:
        raise ValueError(f"the toy model's metacal step {design.toy.step} differs from the "
                         f"configuration's {spec.config.step} (the responses would be wrong)")
    return spec


def run_validation(spec: RunSpec, client=None, progress: bool = True,
                   opened: OpenedInputs | None = None) -> tuple[RunPlan, RunResult]:
    """Plan and run a streamed validation (``spec`` from :func:`streamed_spec`).

    As :func:`~mcalflow.pipeline.run.run_survey` (whose planner cuts a design's members
    range by range: :func:`~mcalflow.pipeline.graph.design_tasks`).

    Parameters
    ----------
    spec : RunSpec
    client : distributed.Client, optional
        None: the current default Dask scheduler.
    progress : bool
    opened : OpenedInputs, optional
        From :func:`~mcalflow.pipeline.plan.open_inputs`.

    Returns
    -------
    (RunPlan, RunResult)
    """
    from mcalflow.pipeline.plan import plan_run
    from mcalflow.pipeline.run import run_survey

    with run_lock(spec.out):
        plan = plan_run(spec, client=client, opened=opened)
        return plan, run_survey(spec, client=client, progress=progress, plan=plan)


def _design(args: argparse.Namespace, step: float) -> SimConfig | ToyDesign:
    """The design the arguments describe (ValueError for a bad option)."""
    if args.kind == "toy":
        from mcalflow.sims.stream import ToyDesign
        from mcalflow.sims.toy import ToyConfig

        if args.n < 1:
            raise ValueError(f"--n must be >= 1 (got {args.n})")
        return ToyDesign(args.n, args.seed, tuple(args.shear), args.rotate, ToyConfig(step=step))
    from mcalflow.sims.cosmos import SizeFluxKDE

    cfg = sim_config(args, paired=True)
    SizeFluxKDE.cosmos()  # the shared data is there, or one error line before any work
    return cfg


def _validate(args: argparse.Namespace) -> int:
    errors = (*USER_ERRORS, ValueError)  # SimConfig refuses bad options with ValueError
    hold = contextlib.ExitStack()
    try:
        options = cluster_options(args)
        if "workers" in options:  # the LocalCluster's workers import while this process does
            start_worker_server(warm=True)
        # dask is imported here, before the cluster's thread imports distributed: two
        # threads importing dask's package at once can see it half initialised (ImportError
        # "partially initialized module 'dask.highlevelgraph'", seen with `mcalflow run`)
        from mcalflow.pipeline.plan import open_inputs
        from mcalflow.pipeline.spec import load_config
        from mcalflow.pipeline.warmup import warm_kernels

        # the workers spawn and import while this process renders and measures two
        # objects (loading the KDE, GalSim and the kernels)
        starting = hold.enter_context(StartingClient(**options))
        config, run = load_config(args.config, {
            "cuts": args.cuts, "batch_size": args.batch_size, "npatch": args.npatch,
            "engine": args.engine,
        })
        spec = streamed_spec(_design(args, config.step), args.out, config=config,
                             cuts=tuple(run["cuts"]), npatch=run["npatch"],
                             batch_size=run["batch_size"], overwrite=args.overwrite)
        hold.enter_context(run_lock(spec.out))
        opened = open_inputs(spec)  # a run directory of another run or simulation: refused
        name, source = next(iter(opened.sources.items()))
        warm_kernels(name, spec.config, source=source, quiet=args.no_progress)
    except errors as err:
        hold.close()
        print(f"mcalflow validate: error: {err}", file=sys.stderr)
        return 2
    except BaseException:  # e.g. Ctrl-C while starting: close the cluster too
        hold.close()
        raise
    with hold:
        try:  # TLS settings and the scheduler checked before anything runs
            client = starting.result()
        except errors as err:
            print(f"mcalflow validate: error: {err}", file=sys.stderr)
            return 2
        plan, result = run_validation(spec, client=client, progress=not args.no_progress,
                                      opened=opened)
    from mcalflow.pipeline.report import format_summary

    summary = result.summary
    print(format_summary(result.sums, plan.shear))
    rate = summary.get("objects_per_second") or 0.0
    fc = summary["flag_counts"]
    print(f"{summary['objects']} objects ({fc['flagged']} with object flags, "
          f"{fc['flagged_any_type']} with a flag on some type) rendered and measured in "
          f"{summary['seconds']:.1f} s ({rate:.1f} objects/s); catalog, sums.nc, "
          f"summary.json, summary.png in {args.out}")
    return 0
