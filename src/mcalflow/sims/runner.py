"""Run an image simulation: Dask bags over index chunks, streamed into MEDS files.

Objects are deterministic functions of ``(seed, index)``, which the run exploits:
with ``preselect`` a first, cheap pass renders only the reference member to measure
S/N and fix which objects every file holds; the main pass then renders all members
of the kept objects in waves of chunks and writes them straight into the MEDS
writers. Memory is bounded by one wave and nothing is staged on disk, whatever ``n``.

The chunks run in this process (no client) or on a Dask cluster, the one ``mcalflow
run`` uses (:func:`mcalflow.pipeline.cluster.dask_client`: a LocalCluster of
single-threaded processes, or an existing scheduler); the files are the same bytes
either way, whatever the number of workers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import ExitStack
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import dask
import dask.bag as db
import numpy as np
import pandas as pd

from mcalflow.io.meds_write import MEDSWriter
from mcalflow.io.zarr_store import write_zarr
from mcalflow.sims.config import SimConfig
from mcalflow.sims.design import Member, SimDescription
from mcalflow.sims.preselect import measured_s2n, preselect_mask
from mcalflow.sims.render import MemberArrays, render_range
from mcalflow.stamps import StampBatch, pixel_jacobian

if TYPE_CHECKING:
    from distributed import Client

#: object-member renderings per task (bounds the data a task sends back)
TASK_RENDERINGS = 1600


def jacobian(cfg: SimConfig) -> np.ndarray:
    """The (constant) pixel Jacobian of every stamp (u along columns)."""
    return pixel_jacobian(cfg.scale)


def reference_member(cfg: SimConfig) -> Member:
    """The member whose measurement decides the preselection."""
    return next(m for m in cfg.members if m.is_reference)


# ------------------------------------------------------------------- tasks
def preselect_task(r: tuple[int, int], cfg: SimConfig) -> dict:
    """Measured S/N of the reference member of objects ``r[0]..r[1]``."""
    ref = reference_member(cfg)
    _, out = render_range(cfg, r[0], r[1], members=[ref])
    a = out[ref.name]
    jac = np.broadcast_to(jacobian(cfg), (len(a.row0), 2, 2))
    s2n, flags = measured_s2n(a.image, a.weight, jac, a.row0, a.col0)
    return {"start": r[0], "s2n": s2n, "flags": flags, "model_s2n": a.model_s2n}


def render_task(item: tuple[tuple[int, int], np.ndarray | None], cfg: SimConfig) -> dict:
    """All members of the kept objects of a range, plus their truth rows.

    ``item`` is the range ``(start, stop)`` and which of its objects the preselection
    kept (None: all), so a task carries its own slice of the mask, not the whole mask.
    """
    r, sub = item
    truth, members = render_range(cfg, r[0], r[1], keep=sub)
    return {"start": r[0], "truth": truth, "members": members,
            "ids": np.arange(r[0], r[1])[sub] if sub is not None else np.arange(r[0], r[1])}


# --------------------------------------------------------------- execution
def auto_chunk_size(n: int, workers: int, n_members: int = 1) -> int:
    """About 8 tasks per worker, 10..500 objects and <= TASK_RENDERINGS renderings each."""
    cap = max(10, TASK_RENDERINGS // max(n_members, 1))
    return int(max(10, min(500, cap, -(-n // (8 * max(workers, 1))))))


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(s, min(s + size, n)) for s in range(0, n, size)]


def _compute(func: Callable, items: Sequence, client: Client | None) -> list:
    """Run ``func`` over ``items`` (one task each) as a Dask bag; results by ``"start"``.

    ``client`` None runs the tasks one after the other in this process.
    """
    bag = db.from_sequence(list(items), npartitions=max(len(items), 1)).map(func)
    out = dask.compute(bag, scheduler="synchronous" if client is None else client)[0]
    return sorted(out, key=lambda r: r["start"])


def _worker_threads(client: Client | None) -> int:
    """Threads that run tasks: 1 in this process, else the cluster's (at least 1)."""
    if client is None:
        return 1
    return max(1, sum(client.nthreads().values()))


def _progress(total: int, desc: str, enabled: bool):
    # here, not at the top: only the driver shows a bar, and the workers that import this
    # module for its render tasks would pay ~0.1 s for tqdm
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="obj", disable=not enabled, smoothing=0.1)


# ------------------------------------------------------------------ output
def member_batch(cfg: SimConfig, a: MemberArrays, ids: np.ndarray) -> StampBatch:
    """The StampBatch of one member's rendered objects."""
    return StampBatch.from_arrays(
        a.image, a.weight, a.psf, jacobian=jacobian(cfg), row0=a.row0, col0=a.col0,
        bmask=a.bmask, ids=ids, noise=a.noise, patch=ids // cfg.patch_size,
    )


def truth_table(cfg: SimConfig, base: pd.DataFrame, model_s2n: dict[str, np.ndarray]
                ) -> pd.DataFrame:
    """One row per (object, member), with the member's shear and MEDS row."""
    meds_row = np.full(len(base), -1, dtype=np.int64)
    kept = base["preselected"].to_numpy()
    meds_row[kept] = np.arange(int(kept.sum()))
    frames = []
    for m in cfg.members:
        df = base.copy()
        df.insert(1, "group", df["id"].to_numpy())
        df.insert(2, "member", m.name)
        df["patch"] = df["id"] // cfg.patch_size
        df["sign"] = m.sign
        df["negate_noise"] = m.negate_noise
        df["rotate"] = m.rotate
        df["g1"] = m.sign * base["g1"]
        df["g2"] = m.sign * base["g2"]
        df["model_s2n"] = model_s2n[m.name]
        df["meds_row"] = meds_row
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def run_sim(cfg: SimConfig, out: str | Path, *, client: Client | None = None,
            chunk_size: int | None = None, zarr: bool = False, overwrite: bool = False,
            progress: bool = True, pixel_dtype: str = "f8") -> SimDescription:
    """Generate a simulation into ``out``: MEDS per member, truth.parquet, sim.json.

    Parameters
    ----------
    cfg : SimConfig
    out : path
        Output directory (created).
    client : distributed.Client, optional
        Render on this cluster (e.g. :func:`mcalflow.pipeline.cluster.dask_client`);
        default: in this process, one chunk after the other. The files do not depend on
        it.
    chunk_size : int, optional
        Objects per task (default :func:`auto_chunk_size` for the cluster's threads).
    zarr : bool
        Also write ``<member>.zarr`` stamp stores.
    overwrite : bool
        Replace existing outputs.
    progress : bool
        Show tqdm progress bars.
    pixel_dtype : {"f8", "f4"}
        MEDS pixel storage.

    Returns
    -------
    SimDescription
        What was written to ``sim.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "sim.json").exists() and not overwrite:
        raise FileExistsError(f"{out / 'sim.json'} exists; pass overwrite=True to replace it")
    members = cfg.members
    ref = reference_member(cfg)
    threads = _worker_threads(client)
    ranges = _chunks(cfg.n, chunk_size or auto_chunk_size(cfg.n, threads, len(members)))
    wave = max(1, 2 * threads)
    with ExitStack() as stack:
        keep, s2n = None, np.full(cfg.n, np.nan)
        ref_model_s2n = np.full(cfg.n, np.nan)
        if cfg.preselect is not None:
            bar = _progress(cfg.n, "preselect", progress)
            for lo in range(0, len(ranges), wave):
                for r in _compute(partial(preselect_task, cfg=cfg), ranges[lo:lo + wave],
                                  client):
                    sl = slice(r["start"], r["start"] + len(r["s2n"]))
                    s2n[sl], ref_model_s2n[sl] = r["s2n"], r["model_s2n"]
                    bar.update(len(r["s2n"]))
                    keep_r = preselect_mask(r["s2n"], r["flags"], cfg.preselect)
                    keep = keep_r if keep is None else np.concatenate([keep, keep_r])
            bar.close()
        total = cfg.n if keep is None else int(keep.sum())
        if total == 0:
            raise ValueError("no object passed the preselection; nothing to write")

        files = {m.name: f"{m.name}.fits" for m in members}
        writers = {}
        for m in members:
            meta = {"sim_kind": cfg.kind, "sim_seed": cfg.seed, "sim_member": m.name,
                    "sim_sign": m.sign, "sim_negate_noise": m.negate_noise,
                    "sim_rotate": m.rotate, "sim_noise_sigma": cfg.noise_sigma}
            writers[m.name] = stack.enter_context(MEDSWriter(
                out / files[m.name], total, cfg.box_size, (cfg.psf_size, cfg.psf_size),
                has_noise=True, has_bmask=True, has_patch=True, pixel_dtype=pixel_dtype,
                metadata=meta, overwrite=overwrite))

        truth, offset = [], 0
        model_s2n = {m.name: np.full(cfg.n, np.nan) for m in members}
        model_s2n[ref.name][:] = ref_model_s2n  # preselected-out objects keep pass-1 values
        bar = _progress(cfg.n, f"{cfg.kind} x{len(members)}", progress)
        task = partial(render_task, cfg=cfg)
        for lo in range(0, len(ranges), wave):
            items = [(r, None if keep is None else keep[r[0]:r[1]])
                     for r in ranges[lo:lo + wave]]
            for r in _compute(task, items, client):
                truth.extend(r["truth"])
                ids = r["ids"]
                for m in members:
                    a = r["members"][m.name]
                    model_s2n[m.name][ids] = a.model_s2n
                    if len(ids) == 0:
                        continue
                    batch = member_batch(cfg, a, ids)
                    writers[m.name].write(offset, batch)
                    if zarr:
                        _write_zarr(out / f"{m.name}.zarr", batch, append=offset > 0)
                offset += len(ids)
                bar.update(len(r["truth"]))
        bar.close()

    base = pd.DataFrame(truth)
    base["preselected"] = True if keep is None else keep
    base["s2n_presel"] = s2n
    truth_table(cfg, base, model_s2n).to_parquet(out / "truth.parquet", index=False)
    desc = SimDescription(
        kind=cfg.kind, n=cfg.n, seed=cfg.seed,
        shear=None if cfg.shear is None else list(cfg.shear),
        noise_sigma=cfg.noise_sigma, members=members, options=cfg.to_dict(),
        n_written=total, files=files,
    )
    desc.write(out / "sim.json")
    return desc


def _write_zarr(path: Path, batch: StampBatch, append: bool) -> None:
    write_zarr(path, batch, append=append, overwrite=not append)


__all__ = ["run_sim", "auto_chunk_size", "member_batch", "truth_table"]
