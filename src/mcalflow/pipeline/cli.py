"""`mcalflow run` and `mcalflow summarize`.

Building the ``mcalflow`` parser imports this module for every sub-command, so the
pipeline's modules (inputs, graph, sums, report: numba kernels, xarray, pyarrow, Dask)
and the dashboard's are imported inside the commands, where the order of the imports
and the cluster's start matters (see :func:`_run`).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

from mcalflow.errors import USER_ERRORS, McalflowValueError
from mcalflow.pipeline.cluster import (
    StartingClient,
    add_cluster_arguments,
    cluster_options,
    dask_client,
    start_worker_server,
    workers_fork,
)
from mcalflow.pipeline.lock import run_lock
from mcalflow.registry import ENGINES


def register(sub) -> None:
    """Add the ``run`` and ``summarize`` sub-commands."""
    p = sub.add_parser("run", help="measure inputs on Dask: Parquet catalog, sums, summary")
    p.add_argument("inputs", nargs="+", help="MEDS files, Zarr stores, globs, or a sim directory")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--config", help="run.yaml with metacal and run options")
    add_cluster_arguments(p)  # --workers | --scheduler, --dashboard-address, --tls-*
    p.add_argument("--paired", action="store_true", help="paired +g/-g simulation directory")
    p.add_argument("--shear", type=float, nargs=2, metavar=("G1", "G2"),
                   help="true shear of the plus half (default from sim.json)")
    p.add_argument("--cut", action="append", dest="cuts", help="a cut (repeatable)")
    p.add_argument("--batch-size", type=int, dest="batch_size")
    p.add_argument("--npatch", type=int)
    p.add_argument("--engine", choices=ENGINES.names, help=ENGINES.help())
    p.add_argument("--seed", type=int)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--overwrite", action="store_true",
                   help="remove a previous run's catalog, sums and summary in --out first")
    p.add_argument("--dry-run", action="store_true",
                   help="print the plan (inputs, objects, parts, tasks, estimated time) only")
    p.add_argument("--dashboard", action="store_true",
                   help="serve the calibration dashboard during the run (needs Panel)")
    p.add_argument("--dashboard-port", type=int, default=0, metavar="P",
                   help="port of --dashboard on 127.0.0.1 (default: a free one)")
    p.set_defaults(func=_run)

    s = sub.add_parser("summarize", help="new cuts from a run's catalog, without re-measuring")
    s.add_argument("out", help="run directory")
    s.add_argument("--cut", action="append", dest="cuts",
                   help="a cut (repeatable); the cuts saved in DIR/cuts.json are added")
    s.add_argument("--npatch", type=int)
    s.add_argument("--partial", action="store_true",
                   help="summarise the complete parts of a run still in progress (or "
                        "stopped); the count of parts is printed")
    add_cluster_arguments(s)
    s.set_defaults(func=_summarize)


def _spec(args: argparse.Namespace):
    """The RunSpec of ``mcalflow run``'s arguments (and ``--config``)."""
    from mcalflow.pipeline.spec import RunSpec, load_config

    config, run = load_config(args.config, _overrides(args))
    return RunSpec(inputs=args.inputs, out=args.out, config=config, cuts=tuple(run["cuts"]),
                   npatch=run["npatch"], batch_size=run["batch_size"], paired=args.paired,
                   shear=tuple(args.shear) if args.shear else None, overwrite=args.overwrite)


def _overrides(args: argparse.Namespace) -> dict:
    """``mcalflow run``'s options over its ``--config`` file (:func:`load_config`)."""
    return {"cuts": args.cuts, "batch_size": args.batch_size, "npatch": args.npatch,
            "engine": args.engine, "seed": args.seed}


def _run(args: argparse.Namespace) -> int:
    hold = contextlib.ExitStack()
    try:
        if args.dry_run:
            return _dry_run(_spec(args), args)
        options = cluster_options(args)
        # the LocalCluster's workers import, and load the run's kernels, while this
        # process imports
        warm = {"inputs": list(args.inputs), "paired": args.paired, "config": args.config,
                "overrides": _overrides(args), "quiet": args.no_progress}
        server_warms = "workers" in options and start_worker_server(warm=warm)
        if args.dashboard:  # Panel is there, or one error line before any work
            from mcalflow.dashboard.server import require_panel

            require_panel()
        # imported before the cluster thread starts: two threads importing dask's modules
        # at once can meet one half-initialised (an ImportError, seen in fresh processes)
        from mcalflow.pipeline.plan import open_inputs, plan_run
        from mcalflow.pipeline.report import format_summary, prefetch_figure_modules
        from mcalflow.pipeline.run import run_survey

        if args.dashboard:  # Panel and Bokeh (~3 s), here for the same reason
            import mcalflow.dashboard.app  # noqa: F401

        # the cluster starts while this process checks the options and reads the inputs'
        # headers; a run refused meanwhile prints only its error (the cluster is closed
        # unannounced)
        # decided before the cluster's thread starts: it sets Dask's (global) start method
        # while it starts the cluster, which workers_fork would read as the user's
        server_warmed = server_warms and workers_fork()
        starting = hold.enter_context(StartingClient(**options))
        spec = _spec(args)
        hold.enter_context(run_lock(spec.out))
        opened = open_inputs(spec)  # missing, unreadable inputs; a run directory in use
        # the kernels: the worker server loaded them for its workers, or they are checked
        # (compiled, the first time) here once, so that the workers do not each compile
        if not server_warmed:
            from mcalflow.pipeline.warmup import warm_kernels  # numba, the kernels: 0.25 s

            path, source = next(iter(opened.sources.items()))
            warm_kernels(path, spec.config, source=source, quiet=args.no_progress)
        # the figure's modules now, on the core the worker server leaves idle while it
        # loads the kernels, rather than beside the measuring workers (with --dashboard,
        # Panel starts meanwhile: the run loads them as it measures, as before)
        if not args.dashboard:
            prefetch_figure_modules()
    except USER_ERRORS as err:
        hold.close()
        print(f"mcalflow run: error: {err}", file=sys.stderr)
        return 2
    except BaseException:  # e.g. Ctrl-C while starting: close the cluster too
        hold.close()
        raise
    with hold:
        try:  # TLS settings and the scheduler checked before anything runs
            client = starting.result()
            # layouts are checked on the workers; run-directory errors before any work
            plan = plan_run(spec, client=client, opened=opened)
            if args.dashboard:  # beside the Dask dashboard; stops with the run
                # here, not at the top: Panel only with --dashboard
                from mcalflow.dashboard.cli import serve_run

                hold.callback(serve_run(spec.out, client, args.dashboard_port).stop)
        except USER_ERRORS as err:
            print(f"mcalflow run: error: {err}", file=sys.stderr)
            return 2
        # the outputs need no cluster: without a dashboard (which serves until the end),
        # the workers shut down while the figure is drawn
        result = run_survey(spec, client=client, progress=not args.no_progress, plan=plan,
                            after_measuring=None if args.dashboard
                            else starting.close_in_background, warm=not server_warmed)
    summary = result.summary
    print(format_summary(result.sums, plan.shear))
    rate = summary.get("objects_per_second") or 0.0
    fc = summary["flag_counts"]
    print(f"{summary['objects']} objects ({fc['flagged']} with object flags, "
          f"{fc['flagged_any_type']} with a flag on some type) in {summary['seconds']:.1f} s "
          f"({rate:.1f} objects/s); catalog, sums.nc, summary.json, summary.png in {args.out}")
    return 0


def _dry_run(spec, args: argparse.Namespace) -> int:
    """Print the plan and a time estimate; write nothing, start no cluster."""
    from mcalflow.pipeline.graph import task_size
    from mcalflow.pipeline.plan import plan_run
    from mcalflow.pipeline.warmup import measure_rate

    t0 = time.perf_counter()
    plan = plan_run(spec, dry_run=True)
    seconds = time.perf_counter() - t0
    first = plan.inputs[0]
    rate = measure_rate(first.path, spec.config, source=first.source)
    workers = None if args.scheduler or getattr(args, "cluster_file", None) else args.workers
    largest = max((task_size(t, spec.batch_size) for t in plan.tasks), default=0)
    print(f"inputs   {len(plan.inputs)}\nobjects  {plan.n_objects}\nparts    {plan.n_parts} "
          f"(batch size {spec.batch_size})\ntasks    {len(plan.tasks)} measuring tasks "
          f"(up to {largest} parts each)\npatches  {plan.patches}\n"
          f"planned  in {seconds:.2f} s")
    per_core = f"{rate:.0f} objects/s on one core of this machine"
    if workers:
        print(f"estimate {_duration(plan.n_objects / (rate * workers))} of measuring on "
              f"{workers} workers at {per_core}")
    else:
        print(f"estimate {_duration(plan.n_objects / rate)} of measuring on one core at "
              f"{per_core} (divide by the number of workers)")
    return 0


def _duration(seconds: float) -> str:
    for unit, size in (("h", 3600), ("min", 60)):
        if seconds >= size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.3g} s"


def _summarize(args: argparse.Namespace) -> int:
    try:
        options = cluster_options(args)
    except USER_ERRORS as err:
        print(f"mcalflow summarize: error: {err}", file=sys.stderr)
        return 2
    if "workers" in options:  # the LocalCluster's workers import while this process does
        start_worker_server()
    from mcalflow.pipeline.report import format_summary
    from mcalflow.pipeline.run import complete_prefix, part_files, summarize_catalog
    from mcalflow.pipeline.saved_cuts import CUTS_JSON, load_saved_cuts
    from mcalflow.pipeline.spec import load_run
    from mcalflow.stats.cuts import check_cuts

    try:
        saved = load_saved_cuts(args.out)  # cuts saved from the dashboard
        args.cuts = list(dict.fromkeys(c.strip() for c in [*(args.cuts or []), *saved]))
        if not args.cuts:
            raise McalflowValueError(f"no cuts: give --cut EXPR (none saved in "
                                     f"{args.out}/{CUTS_JSON})")
        check_cuts(args.cuts)
        n_rows = sum(load_run(args.out)["sizes"].values())
    except USER_ERRORS as err:
        print(f"mcalflow summarize: error: {err}", file=sys.stderr)
        return 2
    try:
        with dask_client(**options, quiet=True) as client:
            t0 = time.perf_counter()
            sums, shear = summarize_catalog(args.out, args.cuts, npatch=args.npatch,
                                            client=client, partial=args.partial)
            seconds = time.perf_counter() - t0
    except USER_ERRORS as err:
        print(f"mcalflow summarize: error: {err}", file=sys.stderr)
        return 2
    if saved:
        print(f"saved cuts ({args.out}/{CUTS_JSON}): " + "; ".join(saved))
    print(format_summary(sums, shear))
    if args.partial:
        present, total = part_files(args.out)
        paired = "" if shear is None else (f"; paired: objects 0..{complete_prefix(args.out)} "
                                           "of every member")
        print(f"summarized the complete parts of {args.out} ({present} of {total} part "
              f"files present{paired}) in {seconds:.1f} s")
        return 0
    print(f"summarized {n_rows} objects of {args.out} in {seconds:.1f} s "
          f"({n_rows / max(seconds, 1e-9):.0f} objects/s)")
    return 0
