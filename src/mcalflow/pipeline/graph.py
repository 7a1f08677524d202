"""The Dask graph: object ranges -> StampBatch -> measure_batch -> Parquet part -> sums.

Pure functions only: :func:`plan_parts` lists the work, :func:`run_part` does one
part on a worker, :func:`build_graph` wires them into a ``dask.bag`` reduction to one
ShearSums. Parts are named by (input, start), so a re-run finds finished parts and
sums their stored rows instead of measuring again (resume). A part counts as finished
only when it reads back with the rows of its range and the token of what it was
measured from (input fingerprint, range, configuration) in its footer, so a replaced
input or a corrupt file is measured again, never trusted. The sums of a part are
always computed from the rows exactly as stored (cast to the catalog schema), so a
resumed run adds the same numbers as a fresh one.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass

import dask.bag as db
import numpy as np
import pyarrow as pa

from mcalflow.batch import measure_batch
from mcalflow.config import MetacalConfig
from mcalflow.io.catalog import conform, part_info, part_name, read_catalog, write_part
from mcalflow.io.fingerprint import fingerprint, token
from mcalflow.io.inputs import open_input
from mcalflow.stats.dask import aggregate
from mcalflow.stats.patches import assign_patches, patches_from_groups
from mcalflow.stats.sums import ShearSums, required_columns


@dataclass(frozen=True)
class Part:
    """One unit of work: objects ``start <= i < stop`` of one input.

    Attributes
    ----------
    input : str
        Input path (MEDS file or Zarr store).
    start, stop : int
    path : str
        Destination Parquet part.
    half : str or None
        ``"plus"``/``"minus"`` for members of paired simulations.
    token : str
        Identity of what the part is measured from (:func:`part_token`); a stored part
        with another token is stale.
    """

    input: str
    start: int
    stop: int
    path: str
    half: str | None = None
    token: str = ""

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


def part_token(input_fp: dict, start: int, stop: int, config: MetacalConfig) -> str:
    """Identity of a part: input fingerprint, object range and measurement configuration."""
    record = json.dumps([token(input_fp), int(start), int(stop), config.to_dict()],
                        sort_keys=True, default=str)
    return hashlib.blake2b(record.encode(), digest_size=16).hexdigest()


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
        """Catalog columns :meth:`sums` reads."""
        return required_columns(list(self.cuts), patch="patch")

    def sums(self, table, half: str | None) -> ShearSums:
        """ShearSums of one measured table; patches are ``patch mod npatch``."""
        patch = table.column("patch").to_numpy() % self.npatch
        return ShearSums.from_table(table, cuts=list(self.cuts), patch=patch, step=self.step,
                                    half=half, npatch=self.npatch)


def plan_parts(
    inputs: list[str],
    catalog_dir: str,
    batch_size: int,
    halves: dict[str, str] | None = None,
    config: MetacalConfig | None = None,
    fingerprints: dict[str, dict] | None = None,
    sizes: dict[str, int] | None = None,
) -> list[Part]:
    """Split every input into parts of at most ``batch_size`` objects.

    Parameters
    ----------
    inputs : list of str
        Input paths (already expanded and validated).
    catalog_dir : str
        Directory of the Parquet parts.
    batch_size : int
        Objects per part (and per StampBatch).
    halves : dict, optional
        ``{input: "plus" | "minus"}`` for paired simulations.
    config : MetacalConfig, optional
        The measurement configuration (part of each part's token; default
        ``MetacalConfig()``).
    fingerprints : dict, optional
        ``{input: fingerprint}`` (:func:`mcalflow.io.fingerprint.fingerprint`), computed
        when not given.
    sizes : dict, optional
        ``{input: number of objects}``, read from the inputs when not given.

    Returns
    -------
    list of Part
    """
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1 (got {batch_size})")
    config = config or MetacalConfig()
    parts = []
    for path in inputs:
        n = sizes[path] if sizes is not None else len(open_input(path))
        fp = fingerprints[path] if fingerprints is not None else fingerprint(path)
        for start in range(0, n, batch_size):
            stop = min(n, start + batch_size)
            parts.append(Part(path, start, stop, os.path.join(catalog_dir, part_name(path, start)),
                              None if halves is None else halves[path],
                              part_token(fp, start, stop, config)))
    names = [p.path for p in parts]
    if len(set(names)) != len(names):
        raise ValueError("two inputs have the same file stem; their catalog parts would clash")
    return parts


def run_part(part: Part, config: MetacalConfig, spec: SumsSpec) -> ShearSums:
    """Measure one part, or sum its stored rows when it is complete already.

    Sums come from the conformed table, the rows exactly as written, so they do not
    depend on whether the part was measured now or read back by a resumed run (and
    there is no second file per part to keep in step with it).
    """
    if part.is_complete():
        return spec.sums(read_catalog([part.path], columns=spec.columns()), part.half)
    batch = open_input(part.input).read_batch(part.start, part.stop)
    table = conform(spec.fill_patches(measure_batch(batch, config)))
    write_part(table, part.path, provenance=part.provenance())
    return spec.sums(table, part.half)


def build_graph(parts: list[Part], config: MetacalConfig, spec: SumsSpec, split_every: int = 8):
    """The lazy reduction of all parts to one ShearSums (a dask Item)."""
    bag = db.from_sequence(parts, npartitions=max(1, len(parts)))
    # partitions hold ShearSums already, so both steps add them (in partition order,
    # which keeps the reduction deterministic for a given partitioning)
    return bag.map(run_part, config=config, spec=spec).reduction(
        aggregate, aggregate, split_every=split_every
    )
