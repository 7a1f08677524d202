"""`mcalflow run` and `mcalflow summarize`."""

from __future__ import annotations

import argparse
import sys

import yaml

from mcalflow.config import MetacalConfig
from mcalflow.pipeline.cluster import add_cluster_arguments
from mcalflow.stats.sums import DEFAULT_CUTS

#: keys of run.yaml that are not MetacalConfig fields
RUN_KEYS = ("cuts", "npatch", "batch_size")
#: what a user can cause (bad inputs, options, cuts, run directories): one error line,
#: exit code 2, no traceback. RuntimeError covers a locked or unfinished run directory.
USER_ERRORS = (ValueError, OSError, RuntimeError, yaml.YAMLError)


def load_config(path: str | None, overrides: dict) -> tuple[MetacalConfig, dict]:
    """MetacalConfig and run options from a YAML file plus command-line overrides.

    Parameters
    ----------
    path : str or None
        ``run.yaml`` with any of: engine, kernel, estimator, step, fixnoise, seed,
        types, symmetrize_mask, max_mfrac, wmom_fwhm, cuts (list), npatch, batch_size.
    overrides : dict
        Values given on the command line (None entries are ignored).

    Returns
    -------
    MetacalConfig, dict
    """
    data = {}
    if path:
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of options")
    data.update({k: v for k, v in overrides.items() if v is not None})
    run = {"cuts": list(DEFAULT_CUTS), "npatch": 100, "batch_size": 100}
    for key in RUN_KEYS:
        if key in data:
            run[key] = data.pop(key)
    if isinstance(run["cuts"], str):
        run["cuts"] = [run["cuts"]]
    return MetacalConfig.from_dict(data), run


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
    p.add_argument("--engine", choices=("galsim", "fourier"))
    p.add_argument("--seed", type=int)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--overwrite", action="store_true",
                   help="remove a previous run's catalog, sums and summary in --out first")
    p.set_defaults(func=_run)

    s = sub.add_parser("summarize", help="new cuts from a run's catalog, without re-measuring")
    s.add_argument("out", help="run directory")
    s.add_argument("--cut", action="append", dest="cuts", required=True)
    s.add_argument("--npatch", type=int)
    s.set_defaults(func=_summarize)


def _run(args: argparse.Namespace) -> int:
    import contextlib

    from mcalflow.pipeline.cluster import ClusterError, cluster_options, dask_client
    from mcalflow.pipeline.lock import run_lock
    from mcalflow.pipeline.survey import RunSpec, format_summary, plan_run, run_survey
    from mcalflow.stats.sums import ShearSums

    hold = contextlib.ExitStack()
    try:
        config, run = load_config(args.config, {
            "cuts": args.cuts, "batch_size": args.batch_size, "npatch": args.npatch,
            "engine": args.engine, "seed": args.seed,
        })
        spec = RunSpec(inputs=args.inputs, out=args.out, config=config, cuts=tuple(run["cuts"]),
                       npatch=run["npatch"], batch_size=run["batch_size"], paired=args.paired,
                       shear=tuple(args.shear) if args.shear else None,
                       overwrite=args.overwrite)
        hold.enter_context(run_lock(spec.out))
        plan = plan_run(spec)  # every input and run-directory error before a cluster starts
    except USER_ERRORS as err:
        hold.close()
        print(f"mcalflow run: error: {err}", file=sys.stderr)
        return 2
    with hold:
        try:  # TLS settings and the scheduler checked before anything runs
            client = hold.enter_context(dask_client(**cluster_options(args)))
        except ClusterError as err:
            print(f"mcalflow run: error: {err}", file=sys.stderr)
            return 2
        summary = run_survey(spec, client=client, progress=not args.no_progress, plan=plan)
    import os

    sums = ShearSums.open(os.path.join(args.out, "sums.nc"))
    shear = tuple(summary["true_shear"]) if "true_shear" in summary else None
    print(format_summary(sums, shear))
    rate = summary.get("objects_per_second") or 0.0
    fc = summary["flag_counts"]
    print(f"{summary['objects']} objects ({fc['flagged']} with object flags, "
          f"{fc['flagged_any_type']} with a flag on some type) in {summary['seconds']:.1f} s "
          f"({rate:.1f} objects/s); catalog, sums.nc, summary.json, summary.png in {args.out}")
    return 0


def _summarize(args: argparse.Namespace) -> int:
    from mcalflow.pipeline.survey import format_summary, summarize_catalog

    try:
        sums, shear = summarize_catalog(args.out, args.cuts, npatch=args.npatch)
    except USER_ERRORS as err:
        print(f"mcalflow summarize: error: {err}", file=sys.stderr)
        return 2
    print(format_summary(sums, shear))
    return 0
