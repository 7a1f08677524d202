"""Run a survey: validate everything first, then measure on Dask and summarise.

A survey is a list of inputs (MEDS files, Zarr stores, glob patterns) or a simulation
directory with ``sim.json`` (paired members become the ``plus``/``minus`` halves).
Outputs in ``DIR``: ``catalog/*.parquet`` (one part per range; a resumed run sums the
parts already there), ``sums.nc`` (the reduced ShearSums), ``summary.json`` and ``run.json``
(what was run, so ``summarize`` can re-cut the catalog without re-measuring).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field

import numpy as np

from mcalflow.config import TYPES, MetacalConfig
from mcalflow.io.catalog import read_catalog, write_bytes_atomic
from mcalflow.io.fingerprint import describe_change, fingerprint
from mcalflow.io.inputs import expand_inputs, open_input
from mcalflow.measure.flags import flag_counts
from mcalflow.pipeline.graph import SumsSpec, build_graph, plan_parts
from mcalflow.pipeline.lock import run_lock
from mcalflow.pipeline.warmup import warm_kernels
from mcalflow.stats.bias import paired_mc
from mcalflow.stats.cuts import check_cuts
from mcalflow.stats.estimate import format_table
from mcalflow.stats.patches import fit_patch_centers, sample_positions
from mcalflow.stats.sums import DEFAULT_CUTS, ShearSums

RUN_JSON = "run.json"
#: columns of the per-cut table printed by `mcalflow run` / `summarize`
SUMMARY_COLUMNS = ("N", "R11", "R22", "RS11", "RS22", "g1", "g1_err", "g2", "g2_err")


@dataclass
class RunSpec:
    """Everything a run needs besides the cluster.

    Attributes
    ----------
    inputs : list of str
        Paths or glob patterns, or one simulation directory (with ``sim.json``).
    out : str
        Output directory.
    config : MetacalConfig
    cuts : tuple of str
    npatch : int
        Jackknife patches (``patch`` column modulo npatch).
    batch_size : int
        Objects per part.
    paired : bool
        Read ``sim.json`` and keep the +g / -g halves apart.
    shear : (float, float) or None
        True shear of the plus half (default: from ``sim.json``).
    overwrite : bool
        Remove a previous run's outputs in ``out`` and start afresh.
    """

    inputs: list[str]
    out: str
    config: MetacalConfig = field(default_factory=MetacalConfig)
    cuts: tuple[str, ...] = DEFAULT_CUTS
    npatch: int = 100
    batch_size: int = 100
    paired: bool = False
    shear: tuple[float, float] | None = None
    overwrite: bool = False

    def __post_init__(self):
        check_cuts(list(self.cuts))  # a bad cut fails here, before any work
        if self.npatch < 2:
            raise ValueError(f"npatch must be >= 2 for jackknife errors (got {self.npatch})")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 (got {self.batch_size})")


@dataclass
class RunPlan:
    """What a run measures, fixed before any work starts (see :func:`plan_run`).

    Attributes
    ----------
    inputs : list of str
    halves : dict or None
        ``{input: "plus" | "minus"}`` for paired runs.
    shear : tuple or None
        True shear of the plus half, for paired runs.
    fingerprints : dict
        ``{input: fingerprint}`` (:mod:`mcalflow.io.fingerprint`).
    parts : list of Part
    centers : ndarray or None
        Sky patch centres, None when patches come from the inputs or object ids.
    patches : str
        How jackknife patches are made, in words (printed and kept in summary.json).
    """

    inputs: list[str]
    halves: dict[str, str] | None
    shear: tuple | None
    fingerprints: dict[str, dict]
    parts: list
    centers: np.ndarray | None
    patches: str

    @property
    def n_objects(self) -> int:
        return sum(p.stop - p.start for p in self.parts)


def resolve_inputs(spec: RunSpec) -> tuple[list[str], dict[str, str] | None, tuple | None]:
    """Expand and open every input (clear errors before work starts).

    A simulation directory (with ``sim.json``) stands for its member files; a paired
    design is measured as one (halves kept apart) whether or not ``paired`` was set.

    Returns
    -------
    inputs : list of str
    halves : dict or None
        ``{input: "plus" | "minus"}`` for paired runs.
    shear : tuple or None
        True shear of the plus half, for paired runs.
    """
    inputs, halves, shear = _expand(spec)
    # opening validates: missing file, truncated FITS, no psf ...
    if sum(len(open_input(path)) for path in inputs) == 0:
        raise ValueError(f"no objects in the inputs {inputs}")
    return inputs, halves, shear


def _expand(spec: RunSpec) -> tuple[list[str], dict[str, str] | None, tuple | None]:
    sim_dirs = [p for p in spec.inputs if os.path.isfile(os.path.join(p, "sim.json"))]
    if spec.paired and (len(spec.inputs) != 1 or not os.path.isdir(spec.inputs[0])):
        raise ValueError("--paired takes one simulation directory (with sim.json)")
    if spec.paired and not sim_dirs:
        raise FileNotFoundError(f"paired run: {os.path.join(spec.inputs[0], 'sim.json')} "
                                "not found")
    if not sim_dirs:
        return expand_inputs(spec.inputs), None, None
    if len(spec.inputs) != 1:
        raise ValueError(f"a simulation directory ({sim_dirs[0]}) is measured on its own; "
                         "pass it alone, or name its member files instead")
    from mcalflow.sims.design import SimDescription

    sim_dir = sim_dirs[0]
    sim_json = os.path.join(sim_dir, "sim.json")
    desc = SimDescription.read(sim_json)
    inputs = [os.path.join(sim_dir, desc.files.get(m.name, f"{m.name}.fits"))
              for m in desc.members]
    signs = {m.sign for m in desc.members}
    if len(desc.members) == 1 or signs != {1, -1}:
        if spec.paired:
            raise ValueError(f"{sim_json}: a paired run needs plus and minus members "
                             f"(this simulation has {[m.name for m in desc.members]})")
        return inputs, None, None
    halves = {path: ("plus" if m.sign > 0 else "minus")
              for path, m in zip(inputs, desc.members, strict=True)}
    shear = tuple(spec.shear) if spec.shear is not None else tuple(desc.shear or (0.0, 0.0))
    if not any(shear):
        raise ValueError("paired run needs a nonzero true shear (--shear g1 g2)")
    return inputs, halves, shear


def sky_patch_centers(inputs: list[str], npatch: int) -> np.ndarray | None:
    """Jackknife patch centres from the positions of inputs that carry no patch column.

    Fitted once, before any work, on a deterministic subsample of all positions, so
    the patch of an object never depends on how the survey is partitioned. None when
    every input has its own patches, or positions are missing, or there are fewer
    distinct positions than patches (all ``ra = dec = 0``, as GalSim's MEDS writer
    leaves them, or fewer objects than ``npatch``): objects are then spread over
    patches by a hash of their id.
    """
    return _patch_plan(inputs, npatch)[0]


def _patch_plan(inputs: list[str], npatch: int) -> tuple[np.ndarray | None, str]:
    ra_all, dec_all, n_own = [], [], 0
    for path in inputs:
        ra, dec, has_patch = open_input(path).positions()
        if has_patch:
            n_own += 1
            continue
        if ra is None or not (np.all(np.isfinite(ra)) and np.all(np.isfinite(dec))):
            return None, f"{npatch} patches by object id (positions missing or not finite)"
        ra_all.append(ra)
        dec_all.append(dec)
    if not ra_all:
        return None, f"{npatch} patches from the inputs' patch column"
    ra, dec = sample_positions(np.concatenate(ra_all), np.concatenate(dec_all))
    distinct = len(np.unique(np.column_stack([ra, dec]), axis=0))
    if distinct < npatch:
        return None, (f"{npatch} patches by object id (only {distinct} distinct sky "
                      f"position{'s' if distinct != 1 else ''} for {npatch} sky patches)")
    return fit_patch_centers(ra, dec, npatch), f"{npatch} sky patches (k-means on ra, dec)"


def plan_run(spec: RunSpec) -> RunPlan:
    """Everything a run needs to know before it starts, checked before any work.

    Opens and validates the inputs, fingerprints them, refuses a run directory that
    holds another run (another configuration, another version of an input), plans the
    parts and the jackknife patches, and writes ``run.json``.

    Raises
    ------
    ValueError, OSError
        With a message for the user: bad inputs, a changed input, a different run.
    """
    inputs, halves, shear = resolve_inputs(spec)
    fingerprints = {path: fingerprint(path) for path in inputs}
    catalog_dir = os.path.join(spec.out, "catalog")
    if spec.overwrite:
        clear_run(spec.out)
    _check_same_run(spec, inputs, fingerprints)
    os.makedirs(catalog_dir, exist_ok=True)
    sizes = {path: len(open_input(path)) for path in inputs}
    parts = plan_parts(inputs, catalog_dir, spec.batch_size, halves, config=spec.config,
                       fingerprints=fingerprints, sizes=sizes)
    centers, patches = _patch_plan(inputs, spec.npatch)
    plan = RunPlan(inputs, halves, shear, fingerprints, parts, centers, patches)
    _write_run_json(spec, plan)
    return plan


def clear_run(out: str) -> None:
    """Remove what a previous run wrote in ``out`` (catalog parts, sums, summary, run.json).

    Only mcalflow's own outputs are removed; anything else in the directory is kept.
    """
    catalog_dir = os.path.join(out, "catalog")
    if os.path.isdir(catalog_dir):
        for name in os.listdir(catalog_dir):
            if name.endswith(".parquet") or name.endswith(".tmp"):
                os.remove(os.path.join(catalog_dir, name))
    for name in (RUN_JSON, "sums.nc", "summary.json", "summary.png"):
        path = os.path.join(out, name)
        if os.path.exists(path):
            os.remove(path)


def run_survey(spec: RunSpec, client=None, progress: bool = True,
               plan: RunPlan | None = None) -> dict:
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
    dict
        The summary (also written to ``summary.json``).
    """
    with run_lock(spec.out):
        return _run_locked(spec, plan or plan_run(spec), client, progress)


def _run_locked(spec: RunSpec, plan: RunPlan, client, progress: bool) -> dict:
    parts = plan.parts
    done = [p.is_complete() for p in parts]
    n_done = sum(done)
    sums_spec = SumsSpec(cuts=tuple(spec.cuts), npatch=spec.npatch, step=spec.config.step,
                         centers=plan.centers)
    n_obj = plan.n_objects
    print(f"mcalflow run: {len(plan.inputs)} inputs, {n_obj} objects, {len(parts)} parts "
          f"({n_done} already complete); jackknife: {plan.patches}", flush=True)

    t0 = time.perf_counter()
    graph = build_graph(parts, spec.config, sums_spec)
    todo = [p for p, d in zip(parts, done, strict=True) if not d]
    if client is not None and todo:  # workers load what the driver compiled, not all compile
        warm_kernels(todo[0].input, spec.config, todo[0].start, quiet=not progress)
    if client is not None:
        future = client.compute(graph)
        if progress:
            from distributed import progress as dask_progress

            dask_progress(future, interval="1s")
            print()
        sums = future.result()
    else:
        from dask.diagnostics import ProgressBar

        if progress:
            with ProgressBar():
                sums = graph.compute()
        else:
            sums = graph.compute()
    elapsed = time.perf_counter() - t0
    write_bytes_atomic(os.path.join(spec.out, "sums.nc"), sums.to_netcdf())
    shear = plan.shear
    summary = summarize_sums(sums, shear)
    summary.update(
        objects=n_obj, parts=len(parts), resumed_parts=n_done, seconds=elapsed,
        objects_per_second=(n_obj / elapsed) if elapsed > 0 else None,
        flag_counts=_flag_counts(os.path.join(spec.out, "catalog")), patches=plan.patches,
    )
    from mcalflow.pipeline.plots import plot_run

    summary["figure"] = plot_run(spec.out, sums, shear, step=spec.config.step)
    text = json.dumps(summary, indent=2, default=_json_default)
    write_bytes_atomic(os.path.join(spec.out, "summary.json"), text.encode())
    return summary


def summarize_sums(sums: ShearSums, shear=None) -> dict:
    """Estimates (and paired m, c) of reduced sums as plain JSON-able data."""
    out = {}
    if sums.has_half:
        for corr in (True, False):
            key = "selection_corrected" if corr else "uncorrected"
            out[f"mc_{key}"] = paired_mc(sums, shear, correct_selection=corr).reset_index(
            ).to_dict(orient="records")
        out["true_shear"] = list(shear)
    else:
        out["estimates"] = sums.estimate().reset_index().to_dict(orient="records")
    return out


def format_summary(sums: ShearSums, shear=None) -> str:
    """The table printed at the end of a run (per cut; m and c for paired runs)."""
    lines = []
    if sums.has_half:
        for h in ("plus", "minus"):
            sub = ShearSums(sums.dataset.sel(half=h, drop=True))
            lines.append(f"-- {h} half --")
            lines.append(format_table(sub.estimate(), SUMMARY_COLUMNS))
        for corr in (True, False):
            mc = paired_mc(sums, shear, correct_selection=corr)
            label = "with" if corr else "WITHOUT"
            lines.append(f"-- m and c, {label} selection correction (g_true = {tuple(shear)}) --")
            lines.append(_format_mc(mc))
    else:
        lines.append(format_table(sums.estimate(), SUMMARY_COLUMNS))
        lines.append("-- without selection correction --")
        lines.append(format_table(sums.estimate(correct_selection=False),
                                  [c for c in SUMMARY_COLUMNS if not c.startswith("RS")]))
    return "\n".join(lines)


def _format_mc(mc) -> str:
    rows = [f"{'cut':<44}{'m':>11}{'+/-':>10}{'c1':>11}{'+/-':>10}{'c2':>11}{'+/-':>10}"]
    for cut, r in mc.iterrows():
        rows.append(f"{str(cut)[:43]:<44}{r['m']:11.2e}{r['m_err']:10.1e}{r['c1']:11.2e}"
                    f"{r['c1_err']:10.1e}{r['c2']:11.2e}{r['c2_err']:10.1e}")
    return "\n".join(rows)


def load_run(out: str) -> dict:
    """The ``run.json`` of a finished or interrupted run."""
    path = os.path.join(out, RUN_JSON)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: is {out} an mcalflow run directory?")
    with open(path) as fh:
        return json.load(fh)


def summarize_catalog(out: str, cuts, npatch: int | None = None) -> tuple[ShearSums, tuple]:
    """ShearSums for new cuts from a run's catalog, without re-measuring.

    Reads only the columns the cuts need, part by part (bounded memory); each part's
    half comes from the input it was measured from.
    """
    run = load_run(out)
    complete, total = _part_status(out, run)
    if complete != total:
        raise RuntimeError(f"{out}: only {complete} of {total} parts are complete; "
                           "re-run `mcalflow run` to finish before summarising")
    spec = SumsSpec(cuts=tuple(cuts), npatch=npatch or run["npatch"], step=run["config"]["step"])
    check_cuts(list(cuts))
    halves = run.get("halves")
    total_sums = None
    for p in run["parts"]:
        table = read_catalog([os.path.join(out, "catalog", p["name"])], columns=spec.columns())
        s = spec.sums(table, halves[p["input"]] if halves else None)
        total_sums = s if total_sums is None else total_sums + s
    shear = tuple(run["shear"]) if run.get("shear") else None
    return total_sums, shear


def _part_status(out: str, run: dict) -> tuple[int, int]:
    from mcalflow.pipeline.graph import Part

    catalog_dir = os.path.join(out, "catalog")
    parts = [Part(p["input"], p["start"], p["stop"], os.path.join(catalog_dir, p["name"]),
                  token=p.get("token", "")) for p in run["parts"]]
    return sum(p.is_complete() for p in parts), len(parts)


def _write_run_json(spec: RunSpec, plan: RunPlan) -> None:
    run = {
        "inputs": plan.inputs, "halves": plan.halves,
        "shear": list(plan.shear) if plan.shear else None,
        "fingerprints": plan.fingerprints,
        "config": spec.config.to_dict(), "cuts": list(spec.cuts), "npatch": spec.npatch,
        "batch_size": spec.batch_size, "patches": plan.patches,
        "parts": [{"input": p.input, "start": p.start, "stop": p.stop,
                   "name": os.path.basename(p.path), "token": p.token} for p in plan.parts],
    }
    write_bytes_atomic(os.path.join(spec.out, RUN_JSON), json.dumps(run, indent=2).encode())


def _check_same_run(spec: RunSpec, inputs, fingerprints: dict[str, dict]) -> None:
    """Resuming with another configuration or a changed input would mix catalogs: refuse."""
    path = os.path.join(spec.out, RUN_JSON)
    if not os.path.exists(path):
        return
    try:
        old = load_run(spec.out)
    except ValueError as err:
        raise ValueError(f"{path} is not readable ({err}); start afresh with --overwrite "
                         "or use a new --out directory") from None
    afresh = "start afresh with --overwrite (replaces the run in it) or use a new --out directory"
    new = {"inputs": inputs, "config": spec.config.to_dict(), "batch_size": spec.batch_size,
           "cuts": list(spec.cuts), "npatch": spec.npatch}
    for key, value in new.items():
        if old.get(key) != value:
            raise ValueError(f"{spec.out} holds a run with a different {key} "
                             f"({old.get(key)!r} != {value!r}); {afresh}")
    old_fps = old.get("fingerprints") or {}
    for path_in in inputs:
        before = old_fps.get(path_in)
        if before != fingerprints[path_in]:
            what = ("no fingerprint was recorded" if before is None
                    else describe_change(before, fingerprints[path_in]))
            raise ValueError(f"input {path_in} changed since the run in {spec.out} began "
                             f"({what}); its finished parts would mix two versions of the "
                             f"input: {afresh}")


def _flag_counts(catalog_dir: str) -> dict:
    """Objects with object-level flags, with any per-type flag, and counts per bit."""
    names = ["flags"] + [f"flags_{t}" for t in TYPES]
    table = read_catalog(catalog_dir, columns=names)
    obj = table.column("flags").to_numpy()
    any_type = np.zeros(len(obj), dtype=np.int64)
    for t in TYPES:
        any_type |= table.column(f"flags_{t}").to_numpy()
    return {"total": int(len(obj)), "flagged": int(np.count_nonzero(obj)),
            "flagged_any_type": int(np.count_nonzero(any_type)), **flag_counts(any_type)}


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)
