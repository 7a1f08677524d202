"""``mcalflow sim {bdk, rg, toy, figures}``: a thin layer over :mod:`mcalflow.sims`.

Building the ``mcalflow`` parser imports this module for every sub-command, so the
modules that render, write and plot (GalSim, numba, Dask, matplotlib) are imported in
the command that uses them.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import Any

from mcalflow.errors import USER_ERRORS, ClusterConfigError
from mcalflow.pipeline.cluster import add_cluster_arguments, cluster_options, dask_client
from mcalflow.sims.config import DEFAULT_FLUX_SCALE, DEFAULT_NOISE_SIGMA, SimConfig


def register(sub) -> None:
    """Add the ``sim`` command group to the ``mcalflow`` sub-parsers."""
    sim = sub.add_parser("sim", help="generate the paper's simulations (MEDS + truth)")
    kinds = sim.add_subparsers(dest="sim_kind", required=True)

    bdk = kinds.add_parser("bdk", help="bulge + disk + knots galaxies (paper section 5.1)")
    design_arguments(bdk, "bdk", shear_default=(0.02, 0.0))
    _image_args(bdk)
    bdk.set_defaults(func=_run_image, kind="bdk")

    rg = kinds.add_parser("rg", help="real COSMOS galaxies, aberrated PSFs (section 5.2)")
    design_arguments(rg, "rg", shear_default=None)
    _image_args(rg)
    rg.add_argument("--field-size", type=int, default=1000,
                    help="objects per random constant-shear field (when --shear is not given)")
    rg.set_defaults(func=_run_image, kind="rg")

    toy = kinds.add_parser("toy", help="analytic toy model of section 9 (catalog output)")
    toy.add_argument("--n", type=int, required=True)
    toy.add_argument("--shear", type=float, nargs=2, default=(0.02, 0.0), metavar=("G1", "G2"))
    toy.add_argument("--seed", type=int, default=0)
    toy.add_argument("--paired", action="store_true")
    toy.add_argument("--rotate", action="store_true")
    toy.add_argument("--out", required=True)
    toy.set_defaults(func=_run_toy)

    fig = kinds.add_parser("figures", help="example stamps (Fig. 2) and S/N histogram (Fig. 3)")
    fig.add_argument("--out", default="docs")
    fig.add_argument("--n", type=int, default=3000, help="objects in the S/N histogram")
    fig.add_argument("--seed", type=int, default=1)
    fig.set_defaults(func=_run_figures)


def design_arguments(p: argparse.ArgumentParser, kind: str,
                     shear_default: tuple[float, float] | None) -> None:
    """The options that decide what is simulated, shared by ``mcalflow sim bdk|rg`` and
    ``mcalflow validate bdk|rg`` (:func:`sim_config` reads them back)."""
    p.add_argument("--n", type=int, required=True, help="number of galaxies")
    p.add_argument("--shear", type=float, nargs=2, default=shear_default, metavar=("G1", "G2"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--negate-noise", action="store_true", help="also the negated-noise pair")
    p.add_argument("--rotate", action="store_true", help="also the 90-degree rotated pairs")
    p.add_argument("--bad-pixels", type=float, default=0.0, metavar="FRAC")
    p.add_argument("--mask-rotate", action="store_true",
                   help="complete each mask with its 90-degree rotation")
    p.add_argument("--noise", type=float, default=DEFAULT_NOISE_SIGMA, help="pixel noise sigma")
    p.add_argument("--flux-scale", type=float, default=DEFAULT_FLUX_SCALE)
    p.add_argument("--patch-size", type=int, default=1, help="galaxies per jackknife patch")
    if kind == "bdk":
        p.add_argument("--stars", type=float, default=0.0, help="fraction of stars (e.g. 0.1)")
        p.add_argument("--no-knots", action="store_true", help="smooth disks without knots")
        p.add_argument("--renderer", choices=("kspace", "galsim"), default="kspace",
                       help="k-space renderer (default; equal to GalSim's drawImage to "
                            "< 1e-4 sigma) or GalSim's drawImage")
    else:
        p.add_argument("--catalog", action="append", default=None, metavar="FILE",
                       help="RealGalaxyCatalog file (repeatable; default the shared ones)")
        p.add_argument("--catalog-dir", default=None, help="directory of the catalog files")


def sim_config(args: argparse.Namespace, *, paired: bool, preselect: float | None = None,
               field_size: int | None = None):
    """The :class:`~mcalflow.sims.config.SimConfig` of :func:`design_arguments` values.

    Parameters
    ----------
    args : argparse.Namespace
        With ``kind`` (``"bdk"`` or ``"rg"``) and the :func:`design_arguments` values.
    paired : bool
    preselect : float, optional
    field_size : int, optional
        Objects per random-shear field (RG without ``--shear``).
    """
    kw = {}
    if args.kind == "bdk":
        kw.update(stars=args.stars, knots=not args.no_knots, renderer=args.renderer)
    else:
        if args.catalog:
            cdir = args.catalog_dir or str(Path(args.catalog[0]).parent)
            kw["catalogs"] = tuple((Path(c).name, cdir) for c in args.catalog)
        if field_size is not None:
            kw["field_size"] = field_size
    return SimConfig(
        kind=args.kind, n=args.n, seed=args.seed,
        shear=None if args.shear is None else tuple(args.shear),
        noise_sigma=args.noise, flux_scale=args.flux_scale, bad_pixels=args.bad_pixels,
        mask_rotate=args.mask_rotate, preselect=preselect, paired=paired,
        negate_noise=args.negate_noise, rotate=args.rotate, patch_size=args.patch_size, **kw,
    )


def _image_args(p: argparse.ArgumentParser) -> None:
    """The options of ``mcalflow sim bdk|rg`` that decide how (and where) it is written."""
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--paired", action="store_true", help="+g and -g members")
    p.add_argument("--preselect", type=float, default=None, metavar="S2N",
                   help="keep objects with admom S/N above this (decided on 'plus')")
    # --workers | --scheduler | --cluster, --dashboard-address, --tls-*: as `mcalflow run`
    add_cluster_arguments(p, default_workers=1, workers_help=(
        "LocalCluster worker processes, one thread each (default 1: no cluster, the "
        "chunks are rendered in this process)"))
    p.add_argument("--chunk-size", type=int, default=None,
                   help="objects per task (default: ~8 tasks per worker, 10..500)")
    p.add_argument("--zarr", action="store_true", help="also write <member>.zarr stores")
    p.add_argument("--f4", action="store_true", help="store pixels as float32")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cluster_for(args: argparse.Namespace) -> dict[str, Any] | None:
    """The :func:`~mcalflow.pipeline.cluster.dask_client` options of ``mcalflow sim``'s
    cluster arguments, or None to render in this process (``--workers 1``, the default).

    Raises
    ------
    ClusterConfigError
        As :func:`~mcalflow.pipeline.cluster.cluster_options`, and for
        ``--dashboard-address`` without a cluster.
    """
    options = cluster_options(args)
    if options.get("workers") != 1:
        return options
    if args.dashboard_address:
        raise ClusterConfigError("--dashboard-address is for a LocalCluster: give --workers "
                                 "2 or more (--workers 1 renders in this process)")
    return None


def _run_image(args) -> int:
    from mcalflow.sims.cosmos import SizeFluxKDE
    from mcalflow.sims.runner import run_sim

    cfg = sim_config(args, paired=args.paired, preselect=args.preselect,
                     field_size=args.field_size if args.kind == "rg" else None)
    with contextlib.ExitStack() as stack:
        try:  # bad cluster options, inputs missing from ../shared/data, a scheduler that
            # does not answer: one error line before any work
            options = cluster_for(args)
            SizeFluxKDE.cosmos()
            client = None if options is None else stack.enter_context(dask_client(**options))
        except USER_ERRORS as err:
            print(f"mcalflow sim: error: {err}", file=sys.stderr)
            return 2
        desc = run_sim(cfg, args.out, client=client, chunk_size=args.chunk_size,
                       zarr=args.zarr, overwrite=args.overwrite, progress=not args.quiet,
                       pixel_dtype="f4" if args.f4 else "f8")
    names = ", ".join(m.name for m in desc.members)
    print(f"wrote {desc.n_written} of {desc.n} objects x [{names}] to {args.out}",
          file=sys.stderr)
    return 0


def _run_toy(args) -> int:
    from mcalflow.sims.toy_run import run_toy

    run_toy(args.out, args.n, tuple(args.shear), args.seed, args.paired, args.rotate)
    return 0


def _run_figures(args) -> int:
    from mcalflow.sims.figures import make_figures

    for path in make_figures(args.out, n=args.n, seed=args.seed):
        print(path)
    return 0
