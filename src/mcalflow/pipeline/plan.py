"""Plan a run once, before any work: inputs, fingerprints, parts and jackknife patches.

One pass over the inputs: the driver reads the headers of each once
(:func:`open_inputs`); the layout of every MEDS file (one read of its ``object_data``
geometry, ~20 ms per 50 000 objects, minutes on one core for a survey of 20 000 files)
is checked where the graph runs, one wave of tasks before any part is measured
(:func:`check_layouts`). The checked reader travels with its parts, so workers read
their ranges without checking the file again. Patch centres are fitted on a bounded
sample of positions.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import dask.bag as db
import numpy as np

from mcalflow.errors import InputNotFoundError, McalflowError, RunError
from mcalflow.io.catalog import part_name
from mcalflow.io.fingerprint import fingerprint
from mcalflow.io.inputs import expand_inputs, open_input
from mcalflow.pipeline.graph import (
    MAX_TASKS,
    InputPlan,
    Layout,
    Task,
    compute,
    config_key,
    plan_tasks,
)
from mcalflow.pipeline.live import PROGRESS_FILE
from mcalflow.pipeline.spec import RUN_JSON, RunSpec, check_same_run, write_run_json
from mcalflow.sims.design import SimDescription
from mcalflow.stats.patches import fit_patch_centers, sample_positions

#: at most this many sky positions are read to fit patch centres (spread evenly over the
#: inputs and their rows), so planning does not grow with the number of objects
MAX_PATCH_SAMPLE = 200_000


@dataclass
class RunPlan:
    """What a run measures, fixed before any work starts (see :func:`plan_run`).

    O(inputs + tasks) in size: parts are never listed on the driver.

    Attributes
    ----------
    inputs : list of InputPlan
    shear : tuple or None
        True shear of the plus half, for paired runs.
    layout : Layout
        Catalog directory, batch size and configuration key of the parts.
    tasks : list of Task
    centers : ndarray or None
        Sky patch centres, None when patches come from the inputs or object ids.
    patches : str
        How jackknife patches are made, in words (printed and kept in summary.json).
    """

    inputs: list[InputPlan]
    shear: tuple | None
    layout: Layout
    tasks: list[Task]
    centers: np.ndarray | None
    patches: str

    @property
    def paths(self) -> list[str]:
        return [inp.path for inp in self.inputs]

    @property
    def halves(self) -> dict[str, str] | None:
        if all(inp.half is None for inp in self.inputs):
            return None
        return {inp.path: inp.half for inp in self.inputs}

    @property
    def n_objects(self) -> int:
        return sum(inp.n for inp in self.inputs)

    @property
    def n_parts(self) -> int:
        return sum(-(-inp.n // self.layout.batch_size) for inp in self.inputs)


@dataclass(frozen=True)
class OpenedInputs:
    """The inputs of a run with their headers read (:func:`open_inputs`).

    Attributes
    ----------
    sources : dict
        ``{path (or name of an opened source): reader}`` in run order; MEDS layouts not
        checked yet.
    fingerprints : dict
        ``{path: fingerprint}`` of the same inputs.
    halves : dict or None
        ``{path: "plus" | "minus"}`` for paired runs.
    shear : tuple or None
        True shear of the plus half, for paired runs.
    """

    sources: dict
    fingerprints: dict
    halves: dict[str, str] | None
    shear: tuple | None


def open_inputs(spec: RunSpec) -> OpenedInputs:
    """Resolve, open (headers only) and fingerprint the inputs of ``spec``, and refuse a
    run directory that holds another run (unless ``spec.overwrite``).

    Cheap (about a millisecond per MEDS file), so every missing, unreadable or
    misnamed input, and a run directory of another run, is reported before a cluster
    starts.

    Raises
    ------
    ValueError, OSError
        With a message for the user: bad inputs, a changed input, a different run.
    """
    items, halves, shear = resolve_inputs(spec)
    sources = {}
    for item in items:
        src = open_input(item, check_layout=False)
        sources[item if isinstance(item, str) else src.name] = src
    paths = list(sources)
    if len(paths) != len(items):
        raise RunError(f"two opened inputs have the same name: {sorted(paths)}")
    stems: dict[str, str] = {}
    for path in paths:  # parts are named by input stem: two inputs must not share one
        other = stems.setdefault(part_name(path, 0), path)
        if other != path:
            raise RunError(f"inputs {other} and {path} have the same file name; their "
                             "catalog parts would overwrite each other (rename one)")
    if sum(len(src) for src in sources.values()) == 0:
        raise RunError(f"no objects in the inputs {paths}")
    fingerprints = {path: _fingerprint(path, src) for path, src in sources.items()}
    if not spec.overwrite:
        check_same_run(spec, paths, fingerprints)
    return OpenedInputs(sources, fingerprints, halves, shear)


def check_layouts(sources: dict, client=None) -> dict:
    """Check the layout of every input whose layout is not checked yet, in parallel.

    On the cluster of ``client``, one task per group of inputs (at most
    :data:`MAX_TASKS`); the checked readers come back (each O(bad objects) in size) to
    travel with their parts. Without a client, in this process, one after another.

    Returns
    -------
    dict
        ``sources`` with checked readers.

    Raises
    ------
    MEDSError
        The first input whose layout disagrees with its pixels.
    """
    todo = [key for key, src in sources.items() if not getattr(src, "layout_checked", True)]
    if not todo:
        return sources
    if client is None:
        checked = [sources[k].check_layout() for k in todo]
    else:
        bag = db.from_sequence([sources[k] for k in todo],
                               npartitions=min(len(todo), MAX_TASKS))
        checked = compute(bag.map(_checked), client)
        errors = [c for c in checked if isinstance(c, Exception)]
        if errors:
            raise errors[0]
    return {**sources, **dict(zip(todo, checked, strict=True))}


def _checked(source):
    """The checked reader, or the user error it raised (returned, not raised, so the
    worker logs no traceback for what is one line for the user)."""
    try:
        return source.check_layout()
    except (McalflowError, OSError) as err:
        return err


def resolve_inputs(spec: RunSpec) -> tuple[list[str], dict[str, str] | None, tuple | None]:
    """Expand the inputs of ``spec`` (a simulation directory stands for its members).

    A paired design is measured as one (halves kept apart) whether or not ``paired``
    was set.

    Returns
    -------
    inputs : list of str
    halves : dict or None
        ``{input: "plus" | "minus"}`` for paired runs.
    shear : tuple or None
        True shear of the plus half, for paired runs.
    """
    return _expand(spec)


def _expand(spec: RunSpec) -> tuple[list, dict[str, str] | None, tuple | None]:
    opened = [x for x in spec.inputs if not isinstance(x, str | os.PathLike)]
    if opened:  # readers built in Python (in-memory batches, streamed simulations)
        if len(opened) != len(spec.inputs):
            raise RunError("opened inputs (StampSource objects) cannot be mixed with paths")
        return _expand_opened(opened, spec)
    sim_dirs = [p for p in spec.inputs if os.path.isfile(os.path.join(p, "sim.json"))]
    if spec.paired and (len(spec.inputs) != 1 or not os.path.isdir(spec.inputs[0])):
        raise RunError("--paired takes one simulation directory (with sim.json)")
    if spec.paired and not sim_dirs:
        raise InputNotFoundError(f"paired run: {os.path.join(spec.inputs[0], 'sim.json')} "
                                "not found")
    if not sim_dirs:
        return expand_inputs(spec.inputs), None, None
    if len(spec.inputs) != 1:
        raise RunError(f"a simulation directory ({sim_dirs[0]}) is measured on its own; "
                         "pass it alone, or name its member files instead")
    sim_dir = sim_dirs[0]
    sim_json = os.path.join(sim_dir, "sim.json")
    desc = SimDescription.read(sim_json)
    inputs = [os.path.join(sim_dir, desc.files.get(m.name, f"{m.name}.fits"))
              for m in desc.members]
    signs = {m.sign for m in desc.members}
    if len(desc.members) == 1 or signs != {1, -1}:
        if spec.paired:
            raise RunError(f"{sim_json}: a paired run needs plus and minus members "
                             f"(this simulation has {[m.name for m in desc.members]})")
        return inputs, None, None
    halves = {path: ("plus" if m.sign > 0 else "minus")
              for path, m in zip(inputs, desc.members, strict=True)}
    shear = tuple(spec.shear) if spec.shear is not None else tuple(desc.shear or (0.0, 0.0))
    if not any(shear):
        raise RunError("paired run needs a nonzero true shear (--shear g1 g2)")
    return inputs, halves, shear


def _expand_opened(opened: list, spec: RunSpec) -> tuple[list, dict | None, tuple | None]:
    """Halves and shear of opened sources: each source of a paired design carries its
    ``half`` (``"plus"`` / ``"minus"``) and ``shear`` (of the plus half), as the streamed
    simulations of :mod:`mcalflow.sims.stream` do; ``spec.shear`` overrides the shear."""
    halves = {src.name: getattr(src, "half", None) for src in opened}
    if all(h is None for h in halves.values()):
        if spec.paired:
            raise RunError("a paired run of opened inputs needs sources that carry their "
                           "half ('plus' / 'minus')")
        return list(opened), None, None
    if set(halves.values()) != {"plus", "minus"}:
        raise RunError(f"a paired run needs plus and minus sources (got {halves})")
    shears = {tuple(getattr(src, "shear", None) or (0.0, 0.0)) for src in opened}
    if spec.shear is None and len(shears) != 1:
        raise RunError(f"the sources of a paired run disagree on the true shear: {shears}")
    shear = tuple(spec.shear) if spec.shear is not None else shears.pop()
    if not any(shear):
        raise RunError("paired run needs a nonzero true shear (--shear g1 g2)")
    return list(opened), halves, shear


def sky_patch_centers(sources: dict, npatch: int) -> np.ndarray | None:
    """Jackknife patch centres from the positions of inputs that carry no patch column.

    Fitted once, before any work, on a deterministic sample of positions (at most
    :data:`MAX_PATCH_SAMPLE`, evenly strided over each input's rows), so the patch of
    an object never depends on how the survey is partitioned. None when every input has
    its own patches, or positions are missing, or there are fewer distinct positions
    than patches (all ``ra = dec = 0``, as GalSim's MEDS writer leaves them, or fewer
    objects than ``npatch``): objects are then spread over patches by a hash of their id.

    Parameters
    ----------
    sources : dict
        ``{path: opened input}`` (:func:`mcalflow.io.open_input`).
    npatch : int
    """
    return _patch_plan(sources, npatch)[0]


def _patch_plan(sources: dict, npatch: int) -> tuple[np.ndarray | None, str]:
    need = {path: src for path, src in sources.items() if not src.has_patch}
    if not need:
        return None, f"{npatch} patches from the inputs' patch column"
    total = sum(len(src) for src in need.values())
    ra_all, dec_all = [], []
    for src in need.values():
        n = len(src)
        take = n if total <= MAX_PATCH_SAMPLE else max(1, n * MAX_PATCH_SAMPLE // total)
        rows = None if take >= n else np.linspace(0, n - 1, take).round().astype(np.int64)
        ra, dec, _ = src.positions(rows=rows)
        if ra is None or not (np.all(np.isfinite(ra)) and np.all(np.isfinite(dec))):
            return None, f"{npatch} patches by object id (positions missing or not finite)"
        ra_all.append(ra)
        dec_all.append(dec)
    ra, dec = sample_positions(np.concatenate(ra_all), np.concatenate(dec_all))
    distinct = len(np.unique(np.column_stack([ra, dec]), axis=0))
    if distinct < npatch:
        return None, (f"{npatch} patches by object id (only {distinct} distinct sky "
                      f"position{'s' if distinct != 1 else ''} for {npatch} sky patches)")
    return fit_patch_centers(ra, dec, npatch), f"{npatch} sky patches (k-means on ra, dec)"


def plan_run(spec: RunSpec, dry_run: bool = False, max_tasks: int = MAX_TASKS, client=None,
             opened: OpenedInputs | None = None) -> RunPlan:
    """Everything a run needs to know before it starts, checked before any work.

    Reads each input's headers once and fingerprints it, refuses a run directory that
    holds another run (another configuration, another version of an input), checks the
    MEDS layouts where the graph runs (``client``; not with ``dry_run``), cuts the work
    into tasks, fits the jackknife patches, and writes ``run.json``. With
    ``dry_run`` nothing is written or removed.

    Parameters
    ----------
    spec : RunSpec
    dry_run : bool
    max_tasks : int
    client : distributed.Client, optional
        Where the layouts are checked; None checks them in this process.
    opened : OpenedInputs, optional
        From :func:`open_inputs` (e.g. before a cluster was started); opened here when
        omitted.

    Raises
    ------
    ValueError, OSError
        With a message for the user: bad inputs, a changed input, a different run.
    """
    opened = opened or open_inputs(spec)
    sources, halves = opened.sources, opened.halves
    if not dry_run:
        sources = check_layouts(sources, client)
    inputs = [InputPlan(path, len(src), opened.fingerprints[path],
                        None if halves is None else halves[path], src)
              for path, src in sources.items()]
    if spec.overwrite and not dry_run:
        clear_run(spec.out)
    catalog_dir = os.path.join(spec.out, "catalog")
    if not dry_run:
        os.makedirs(catalog_dir, exist_ok=True)
    layout = Layout(catalog_dir, spec.batch_size, config_key(spec.config))
    tasks = plan_tasks(inputs, spec.batch_size, max_tasks)
    centers, patches = _patch_plan(sources, spec.npatch)
    plan = RunPlan(inputs, opened.shear, layout, tasks, centers, patches)
    if not dry_run:
        write_run_json(spec, plan)
    return plan


def _fingerprint(path: str, source) -> dict:
    """A file's or store's fingerprint, or the one an opened reader gives of itself."""
    if hasattr(source, "fingerprint"):
        return source.fingerprint()
    return fingerprint(path)


def clear_run(out: str) -> None:
    """Remove what a previous run wrote in ``out`` (catalog parts, sums, summary, live
    progress, run.json).

    Only mcalflow's own outputs are removed; anything else in the directory is kept,
    including the cuts a user saved from the dashboard (``cuts.json``).
    """
    catalog_dir = os.path.join(out, "catalog")
    if os.path.isdir(catalog_dir):
        for name in os.listdir(catalog_dir):
            if name.endswith(".parquet") or name.endswith(".tmp"):
                os.remove(os.path.join(catalog_dir, name))
    for name in (RUN_JSON, "sums.nc", "summary.json", "summary.png", PROGRESS_FILE):
        path = os.path.join(out, name)
        if os.path.exists(path):
            os.remove(path)
