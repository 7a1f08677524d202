"""The Dask graph: object ranges -> StampBatch -> measure_batch -> Parquet part -> sums.

Pure functions only. The planner describes each input once (:class:`InputPlan`) and
cuts the survey into at most :data:`MAX_TASKS` tasks (:func:`plan_tasks`), each a
contiguous run of parts (for the members of a paired design, of object ranges: range
``k`` of every member together); nothing on the driver is per part or per object. A worker
expands its task into parts (:func:`task_parts`), measures each (:func:`run_part`), writes
it and returns the sums; :func:`build_graph` wires the tasks into a ``dask.bag``
reduction to one :class:`Totals`.

Parts are named by (input, start), so a re-run finds finished parts and sums their
stored rows instead of measuring again (resume). A part counts as finished only when it
reads back with the rows of its range and the token of what it was measured from (input
fingerprint, range, configuration) in its footer, so a replaced input or a corrupt file
is measured again, never trusted. The sums of a part are always computed from the rows
exactly as stored (cast to the catalog schema), so a resumed run adds the same numbers
as a fresh one. Tasks depend only on the plan, never on the workers, so the reduction
adds in the same order on any cluster.
"""

from __future__ import annotations

import hashlib
import json
import operator
import os
from dataclasses import dataclass, field
from functools import partial, reduce

import dask.bag as db
import numpy as np
import pyarrow as pa
from dask.diagnostics import ProgressBar

from mcalflow.config import MetacalConfig
from mcalflow.errors import McalflowValueError
from mcalflow.io.catalog import conform, part_info, part_name, read_catalog, write_part
from mcalflow.io.fingerprint import fingerprint, token
from mcalflow.io.inputs import open_input
from mcalflow.io.protocol import StampSource, has_rows
from mcalflow.numerics import NUMERICS_VERSION
from mcalflow.stats.patches import assign_patches, patches_from_groups
from mcalflow.stats.report import REPORT_COLUMNS, RunReport
from mcalflow.stats.sums import ShearSums, required_columns

#: most tasks in one graph: a scheduler holds a few thousand tasks with ease, while one
#: task per part would be 2e6 tasks for 1e9 objects at 500 per part.
MAX_TASKS = 4096
#: objects a task should hold once a run has enough of them (:func:`partition_size`):
#: each task costs ~10 ms of the driver's and the workers' event loops, ~0.5% of a task
#: of this size (about 2 s of one core)
TASK_OBJECTS = 2000
#: a run keeps at least this many tasks (when it has that many parts), so that small
#: runs still spread over the workers and report progress
MIN_TASKS = 64
#: most members of one paired design (+/-g, +/-noise, 90-degree rotations: 8) that are
#: cut into tasks range by range (:func:`plan_tasks`); more inputs are tiles of a survey,
#: cut input by input so that a task reads few files
MAX_DESIGN_MEMBERS = 8


@dataclass(frozen=True)
class Part:
    """One unit of work: objects ``start <= i < stop`` of one input.

    Attributes
    ----------
    input : str
        Input path (MEDS file or Zarr store) or name.
    start, stop : int
    path : str
        Destination Parquet part.
    half : str or None
        ``"plus"``/``"minus"`` for members of paired simulations.
    token : str
        Identity of what the part is measured from (:func:`part_token`); a stored part
        with another token is stale.
    source : StampSource or None
        The input opened (and validated) by the planner; workers read from it without
        opening and validating the file again. None: opened from ``input`` when needed.
    """

    input: str
    start: int
    stop: int
    path: str
    half: str | None = None
    token: str = ""
    source: StampSource | None = field(default=None, compare=False, repr=False)

    def is_complete(self) -> bool:
        """The part reads back: valid footer, the rows of its range, its own token.

        Parts are written atomically (whole or absent), but a file can still be
        truncated or replaced behind our back, or come from another version of the
        input; all of those are measured again.
        """
        info = part_info(self.path)
        if info is None:
            return False
        rows, provenance = info
        return (rows == self.stop - self.start and provenance is not None
                and provenance.get("token") == self.token)

    def provenance(self) -> dict:
        """The record written into the part's footer."""
        return {"input": self.input, "start": self.start, "stop": self.stop,
                "token": self.token}


def part_token(input_fp: dict, start: int, stop: int, config: MetacalConfig | str) -> str:
    """Identity of a part: input fingerprint, object range and measurement configuration.

    ``config`` may be given as its :func:`config_key`.
    """
    key = config if isinstance(config, str) else config_key(config)
    record = json.dumps([token(input_fp), int(start), int(stop), key])
    return hashlib.blake2b(record.encode(), digest_size=16).hexdigest()


def config_key(config: MetacalConfig, numerics: int | None = NUMERICS_VERSION) -> str:
    """A short hash of a measurement configuration and the numerics version.

    Parameters
    ----------
    config : MetacalConfig
    numerics : int or None
        :data:`mcalflow.measurement.NUMERICS_VERSION` of the measuring code (default:
        this one's); ``None`` for a run recorded before there were versions, whose keys
        hashed the configuration alone.
    """
    record = config.to_dict()
    if numerics is not None:
        record = {**record, "numerics": int(numerics)}
    text = json.dumps(record, sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


@dataclass(frozen=True)
class InputPlan:
    """One input of a run, as the planner saw it (no per-object state).

    Attributes
    ----------
    path : str
        Input path (or name of an in-memory source).
    n : int
        Number of objects.
    fingerprint : dict
        :func:`mcalflow.io.fingerprint.fingerprint` of the input when planned.
    half : str or None
        ``"plus"``/``"minus"`` for members of paired simulations.
    source : StampSource or None
        The opened (validated) reader; workers read from it without validating the
        file again. None: opened from ``path`` when needed.
    """

    path: str
    n: int
    fingerprint: dict
    half: str | None = None
    source: StampSource | None = field(default=None, compare=False, repr=False)

    def open(self) -> StampSource:
        """The reader of this input."""
        return self.source if self.source is not None else open_input(self.path)


@dataclass(frozen=True)
class Layout:
    """How an input's objects become catalog parts.

    Attributes
    ----------
    catalog_dir : str
    batch_size : int
        Objects per part; parts start at multiples of it.
    config_key : str
        :func:`config_key` of the measurement configuration (part of every token).
    """

    catalog_dir: str
    batch_size: int
    config_key: str

    def parts(self, inp: InputPlan, start: int = 0, stop: int | None = None) -> list[Part]:
        """The parts of input ``inp`` from object ``start`` (a multiple of the batch
        size) to ``stop`` (default: the end)."""
        stop = inp.n if stop is None else stop
        bs = self.batch_size
        return [Part(inp.path, s, min(inp.n, s + bs),
                     os.path.join(self.catalog_dir, part_name(inp.path, s)), inp.half,
                     part_token(inp.fingerprint, s, min(inp.n, s + bs), self.config_key),
                     inp.source)
                for s in range(start, stop, bs)]


@dataclass(frozen=True)
class Task:
    """A contiguous run of parts: ``(input, start, stop)`` object ranges, in order."""

    segments: tuple[tuple[InputPlan, int, int], ...]


def plan_tasks(inputs: list[InputPlan], batch_size: int,
               max_tasks: int = MAX_TASKS) -> list[Task]:
    """Cut the parts of all inputs into at most ``max_tasks`` tasks of equal part counts.

    The members of one paired design (:func:`is_design`) are cut range by range
    (:func:`design_tasks`), so that the finished tasks always hold the same objects of
    every member and sums taken while the run is in flight (the live dashboard) pair
    them; any other set of inputs is cut input by input. O(inputs + tasks): parts are
    never listed. The grouping depends only on the inputs, the batch size and
    ``max_tasks`` (never on the cluster, so the sums' order of addition does not either).
    """
    if batch_size < 1:
        raise McalflowValueError("batch size must be >= 1", batch_size)
    if is_design(inputs):
        return design_tasks(inputs, batch_size, max_tasks)
    counts = [-(-inp.n // batch_size) for inp in inputs]
    per_task = partition_size(sum(counts), batch_size, max_tasks)
    tasks, current, room = [], [], per_task
    for inp, count in zip(inputs, counts, strict=True):
        first = 0
        while first < count:
            take = min(room, count - first)
            current.append((inp, first * batch_size, min(inp.n, (first + take) * batch_size)))
            first += take
            room -= take
            if room == 0:
                tasks.append(Task(tuple(current)))
                current, room = [], per_task
    if current:
        tasks.append(Task(tuple(current)))
    return tasks


def is_design(inputs: list[InputPlan]) -> bool:
    """Whether ``inputs`` are the members of one paired design: 2 to
    :data:`MAX_DESIGN_MEMBERS` inputs, each in a half, all of one length (object ``k`` of
    each is the same galaxy, as ``mcalflow sim --paired`` writes them)."""
    return (2 <= len(inputs) <= MAX_DESIGN_MEMBERS
            and all(inp.half is not None for inp in inputs)
            and len({inp.n for inp in inputs}) == 1)


def design_tasks(inputs: list[InputPlan], batch_size: int,
                 max_tasks: int = MAX_TASKS) -> list[Task]:
    """Tasks in which object range ``k`` of every input is measured together.

    Each task holds the parts of one or more consecutive ranges, range by range and,
    within a range, one part per input in input order (at most ``max_tasks`` tasks).

    Parameters
    ----------
    inputs : list of InputPlan
        The members of one design (all of the same length).
    batch_size : int
    max_tasks : int

    Returns
    -------
    list of Task
    """
    sizes = {inp.n for inp in inputs}
    if len(sizes) != 1:
        raise McalflowValueError("the members of a design have one length", sorted(sizes))
    n = sizes.pop()
    n_ranges = -(-n // batch_size)
    per = partition_size(n_ranges, batch_size * len(inputs), max_tasks)
    return [Task(tuple((inp, r * batch_size, min(n, (r + 1) * batch_size))
                       for r in range(first, min(first + per, n_ranges)) for inp in inputs))
            for first in range(0, n_ranges, per)]


def partition_size(n_parts: int, part_objects: int, max_tasks: int = MAX_TASKS) -> int:
    """Parts per task: enough for :data:`TASK_OBJECTS` objects while that leaves at least
    :data:`MIN_TASKS` tasks, and always enough for at most ``max_tasks`` tasks.

    Parameters
    ----------
    n_parts : int
        Parts (for a paired design, object ranges) to cut.
    part_objects : int
        Objects per part (per range: the batch size times the design's members).
    max_tasks : int
    """
    fill = -(-TASK_OBJECTS // max(1, part_objects))
    spread = max(1, (n_parts - 1) // (MIN_TASKS - 1))  # the most that keeps MIN_TASKS
    return max(1, -(-n_parts // max_tasks), min(fill, spread))


def task_size(task: Task, batch_size: int) -> int:
    """The number of parts of a task (without listing them)."""
    return sum(-(-(stop - start) // batch_size) for _, start, stop in task.segments)


def task_parts(task: Task, layout: Layout) -> list[Part]:
    """The parts of a task, in order."""
    return [p for inp, start, stop in task.segments for p in layout.parts(inp, start, stop)]


def plan_parts(
    inputs: list[str],
    catalog_dir: str,
    batch_size: int,
    halves: dict[str, str] | None = None,
    config: MetacalConfig | None = None,
) -> list[Part]:
    """Every part of ``inputs`` (a convenience for small runs and tests).

    Parameters
    ----------
    inputs : list of str
        Input paths.
    catalog_dir : str
        Directory of the Parquet parts.
    batch_size : int
        Objects per part.
    halves : dict, optional
        ``{input: "plus" | "minus"}`` for paired simulations.
    config : MetacalConfig, optional
        The measurement configuration (part of each part's token; default
        ``MetacalConfig()``).
    """
    if batch_size < 1:
        raise McalflowValueError("batch size must be >= 1", batch_size)
    layout = Layout(catalog_dir, batch_size, config_key(config or MetacalConfig()))
    parts = []
    for path in inputs:
        source = open_input(path)
        inp = InputPlan(path, len(source), fingerprint(path),
                        None if halves is None else halves[path], source)
        parts.extend(layout.parts(inp))
    return parts


@dataclass(frozen=True, eq=False)
class SumsSpec:
    """How a part's catalog is turned into ShearSums.

    Attributes
    ----------
    cuts : tuple of str
    npatch : int
        Jackknife patches: the catalog ``patch`` (a group id) modulo npatch.
    step : float
    centers : ndarray or None
        Sky patch centres (:func:`mcalflow.stats.patches.fit_patch_centers`) for
        objects without a patch of their own; without centres (or positions) such
        objects are spread over patches by a hash of their id.
    """

    cuts: tuple[str, ...]
    npatch: int
    step: float
    centers: np.ndarray | None = None

    def fill_patches(self, table: pa.Table) -> pa.Table:
        """The table with ``patch`` set where the input had none (``patch < 0``)."""
        patch = table.column("patch").to_numpy().copy()
        need = patch < 0
        if not need.any():
            return table
        ra = table.column("ra").to_numpy()[need]
        dec = table.column("dec").to_numpy()[need]
        ids = table.column("id").to_numpy()[need]
        if self.centers is not None and np.all(np.isfinite(ra) & np.isfinite(dec)):
            patch[need] = assign_patches(ra, dec, self.centers)
        else:
            patch[need] = patches_from_groups(ids, self.npatch)
        index = table.column_names.index("patch")
        return table.set_column(index, table.schema.field("patch"), pa.array(patch))

    def columns(self) -> list[str]:
        """Catalog columns :meth:`totals` reads."""
        return sorted(set(required_columns(list(self.cuts), patch="patch")) | set(REPORT_COLUMNS))

    def sums(self, table, half: str | None) -> ShearSums:
        """ShearSums of one measured table; patches are ``patch mod npatch``."""
        patch = table.column("patch").to_numpy() % self.npatch
        return ShearSums.from_table(table, cuts=list(self.cuts), patch=patch, step=self.step,
                                    half=half, npatch=self.npatch)

    def totals(self, table, half: str | None, resumed: bool = False) -> Totals:
        """Shear sums and report counts of one measured (or, ``resumed``, stored) part."""
        report = RunReport.from_table(table, self.step, self.npatch, resumed=resumed)
        return Totals(self.sums(table, half), report)

    def missing(self, half: str | None) -> Totals:
        """Zero sums for a part that is not there, counted as missing."""
        sums = ShearSums.empty(list(self.cuts), step=self.step, half=half is not None,
                               npatch=self.npatch)
        return Totals(sums, RunReport.empty(self.npatch, missing=1))


@dataclass(frozen=True, eq=False)
class Totals:
    """Everything a run reduces: the shear sums and the report counts (merge with ``+``)."""

    sums: ShearSums
    report: RunReport

    def __add__(self, other: Totals) -> Totals:
        return Totals(self.sums + other.sums, self.report + other.report)


def run_part(part: Part, config: MetacalConfig, spec: SumsSpec) -> Totals:
    """Measure one part, or sum its stored rows when it is complete already.

    Sums come from the conformed table, the rows exactly as written, so they do not
    depend on whether the part was measured now or read back by a resumed run (and
    there is no second file per part to keep in step with it).
    """
    if part.is_complete():
        return sum_part(part, spec, resumed=True)
    source = part.source if part.source is not None else open_input(part.input)
    if has_rows(source):  # a source of measured rows (the toy model): nothing to measure
        table = source.read_table(part.start, part.stop)
    else:
        # here: the driver imports this module without the kernels (the workers have
        # them from mcalflow.pipeline.preload)
        from mcalflow.measurement import measure_batch

        table = measure_batch(source.read_batch(part.start, part.stop), config)
    table = conform(spec.fill_patches(table))
    write_part(table, part.path, provenance=part.provenance())
    return spec.totals(table, part.half)


def sum_part(part: Part, spec: SumsSpec, resumed: bool = False) -> Totals:
    """Totals of a stored part, reading only the columns ``spec`` needs."""
    table = read_catalog([part.path], columns=spec.columns())
    return spec.totals(table, part.half, resumed=resumed)


def run_task(task: Task, layout: Layout, config: MetacalConfig | None,
             spec: SumsSpec) -> Totals:
    """One task: its parts in order, measured (or with ``config=None`` only summed, a
    part that is not complete counting as missing), added left to right."""
    totals = None
    for part in task_parts(task, layout):
        if config is not None:
            t = run_part(part, config, spec)
        elif part.is_complete():
            t = sum_part(part, spec)
        else:
            t = spec.missing(part.half)
        totals = t if totals is None else totals + t
    return totals


def _run_tasks(tasks, layout: Layout, config: MetacalConfig | None, spec: SumsSpec) -> Totals:
    return reduce(operator.add, (run_task(t, layout, config, spec) for t in tasks))


def _add(items) -> Totals:
    return reduce(operator.add, items)


def build_graph(tasks: list[Task], layout: Layout, config: MetacalConfig | None,
                spec: SumsSpec, split_every: int = 8):
    """The lazy reduction of all tasks to one :class:`Totals` (a dask Item).

    One bag partition per task; ``config=None`` only sums stored parts (``summarize``).
    """
    bag = db.from_sequence(tasks, partition_size=1)
    return bag.reduction(partial(_run_tasks, layout=layout, config=config, spec=spec), _add,
                         split_every=split_every)


def compute(graph, client=None, progress: bool = False):
    """Compute a dask collection (e.g. of :func:`build_graph`) on ``client``, or the default
    scheduler, with a progress bar if asked."""
    if client is not None:
        future = client.compute(graph)
        if progress:
            # distributed only with a client: a dry run or a run in this process has none
            from distributed import progress as dask_progress

            dask_progress(future, interval="1s")
            print()
        return future.result()
    if progress:
        with ProgressBar():
            return graph.compute()
    return graph.compute()
