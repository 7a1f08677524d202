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
from mcalflow.io.catalog import read_catalog
from mcalflow.io.inputs import expand_inputs, open_input
from mcalflow.measure.flags import flag_counts
from mcalflow.pipeline.graph import SumsSpec, build_graph, plan_parts
from mcalflow.stats.bias import paired_mc
from mcalflow.stats.cuts import parse_cuts
from mcalflow.stats.estimate import format_table
from mcalflow.stats.patches import fit_patch_centers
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
    """

    inputs: list[str]
    out: str
    config: MetacalConfig = field(default_factory=MetacalConfig)
    cuts: tuple[str, ...] = DEFAULT_CUTS
    npatch: int = 100
    batch_size: int = 100
    paired: bool = False
    shear: tuple[float, float] | None = None

    def __post_init__(self):
        parse_cuts(list(self.cuts))  # a bad cut fails here, before any work
        if self.npatch < 2:
            raise ValueError(f"npatch must be >= 2 for jackknife errors (got {self.npatch})")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 (got {self.batch_size})")


def resolve_inputs(spec: RunSpec) -> tuple[list[str], dict[str, str] | None, tuple | None]:
    """Expand and open every input (clear errors before work starts).

    Returns
    -------
    inputs : list of str
    halves : dict or None
        ``{input: "plus" | "minus"}`` for paired runs.
    shear : tuple or None
        True shear of the plus half, for paired runs.
    """
    if spec.paired:
        if len(spec.inputs) != 1 or not os.path.isdir(spec.inputs[0]):
            raise ValueError("--paired takes one simulation directory (with sim.json)")
        from mcalflow.sims.design import SimDescription

        sim_json = os.path.join(spec.inputs[0], "sim.json")
        if not os.path.exists(sim_json):
            raise FileNotFoundError(f"paired run: {sim_json} not found")
        desc = SimDescription.read(sim_json)
        inputs, halves = [], {}
        for m in desc.members:
            path = os.path.join(spec.inputs[0], desc.files.get(m.name, f"{m.name}.fits"))
            inputs.append(path)
            halves[path] = "plus" if m.sign > 0 else "minus"
        if set(halves.values()) != {"plus", "minus"}:
            raise ValueError(f"{sim_json}: a paired run needs plus and minus members")
        shear = tuple(spec.shear) if spec.shear is not None else tuple(desc.shear)
        if not any(shear):
            raise ValueError("paired run needs a nonzero true shear (--shear g1 g2)")
    else:
        inputs, halves, shear = expand_inputs(spec.inputs), None, None
    # opening validates: missing file, truncated FITS, no psf ...
    if sum(len(open_input(path)) for path in inputs) == 0:
        raise ValueError(f"no objects in the inputs {inputs}")
    return inputs, halves, shear


def sky_patch_centers(inputs: list[str], npatch: int) -> np.ndarray | None:
    """Jackknife patch centres from the positions of inputs that carry no patch column.

    Fitted once, before any work, on a deterministic subsample of all positions, so
    the patch of an object never depends on how the survey is partitioned. None when
    every input has its own patches, or positions are missing.
    """
    ra_all, dec_all = [], []
    for path in inputs:
        ra, dec, has_patch = open_input(path).positions()
        if has_patch:
            continue
        if ra is None or not (np.all(np.isfinite(ra)) and np.all(np.isfinite(dec))):
            return None
        ra_all.append(ra)
        dec_all.append(dec)
    if not ra_all:
        return None
    return fit_patch_centers(np.concatenate(ra_all), np.concatenate(dec_all), npatch)


def run_survey(spec: RunSpec, client=None, progress: bool = True) -> dict:
    """Measure a survey and write catalog, sums and summary.

    Parameters
    ----------
    spec : RunSpec
    client : distributed.Client, optional
        Where to compute; None uses the current default scheduler (e.g. in tests,
        ``dask.config.set(scheduler="sync")``).
    progress : bool
        Show a progress bar.

    Returns
    -------
    dict
        The summary (also written to ``summary.json``).
    """
    inputs, halves, shear = resolve_inputs(spec)
    catalog_dir = os.path.join(spec.out, "catalog")
    os.makedirs(catalog_dir, exist_ok=True)
    _check_same_run(spec, inputs)
    parts = plan_parts(inputs, catalog_dir, spec.batch_size, halves)
    n_done = sum(p.is_complete() for p in parts)
    centers = sky_patch_centers(inputs, spec.npatch)
    sums_spec = SumsSpec(cuts=tuple(spec.cuts), npatch=spec.npatch, step=spec.config.step,
                         centers=centers)
    _write_run_json(spec, inputs, halves, shear, parts)
    n_obj = sum(p.stop - p.start for p in parts)
    print(f"mcalflow run: {len(inputs)} inputs, {n_obj} objects, {len(parts)} parts "
          f"({n_done} already complete)", flush=True)

    t0 = time.perf_counter()
    graph = build_graph(parts, spec.config, sums_spec)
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
    sums.to_netcdf(os.path.join(spec.out, "sums.nc"))
    summary = summarize_sums(sums, shear)
    summary.update(
        objects=n_obj, parts=len(parts), resumed_parts=n_done, seconds=elapsed,
        objects_per_second=(n_obj / elapsed) if elapsed > 0 else None,
        flag_counts=_flag_counts(catalog_dir),
    )
    from mcalflow.pipeline.plots import plot_run

    summary["figure"] = plot_run(spec.out, sums, shear, step=spec.config.step)
    with open(os.path.join(spec.out, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2, default=_json_default)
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
    parse_cuts(list(cuts))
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
    parts = [Part(p["input"], p["start"], p["stop"], os.path.join(catalog_dir, p["name"]))
             for p in run["parts"]]
    return sum(p.is_complete() for p in parts), len(parts)


def _write_run_json(spec: RunSpec, inputs, halves, shear, parts) -> None:
    run = {
        "inputs": inputs, "halves": halves, "shear": list(shear) if shear else None,
        "config": spec.config.to_dict(), "cuts": list(spec.cuts), "npatch": spec.npatch,
        "batch_size": spec.batch_size,
        "parts": [{"input": p.input, "start": p.start, "stop": p.stop,
                   "name": os.path.basename(p.path)} for p in parts],
    }
    with open(os.path.join(spec.out, RUN_JSON), "w") as fh:
        json.dump(run, fh, indent=2)


def _check_same_run(spec: RunSpec, inputs) -> None:
    """Resuming with another configuration would mix catalogs: refuse clearly."""
    path = os.path.join(spec.out, RUN_JSON)
    if not os.path.exists(path):
        return
    old = load_run(spec.out)
    new = {"inputs": inputs, "config": spec.config.to_dict(), "batch_size": spec.batch_size,
           "cuts": list(spec.cuts), "npatch": spec.npatch}
    for key, value in new.items():
        if old.get(key) != value:
            raise ValueError(f"{spec.out} holds a run with a different {key} "
                             f"({old.get(key)!r} != {value!r}); use a new --out directory")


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
