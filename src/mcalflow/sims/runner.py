"""Run an image simulation: a Dask bag over index chunks, then MEDS + truth output.

Each chunk renders every member of its objects and saves them to a temporary
``.npz``; once all chunks are done (and the preselection has fixed how many objects
each file holds) the members are streamed chunk by chunk into MEDS files, so memory
stays bounded by one chunk whatever ``n``.
"""

from __future__ import annotations

import secrets
import shutil
from pathlib import Path

import dask
import dask.bag as db
import numpy as np
import pandas as pd

from mcalflow.sims.config import SimConfig
from mcalflow.sims.design import SimDescription
from mcalflow.sims.preselect import measured_s2n, preselect_mask
from mcalflow.sims.render import render_range
from mcalflow.stamps import StampBatch, pixel_jacobian

ARRAYS = ("image", "noise", "weight", "bmask", "psf", "row0", "col0")


def jacobian(cfg: SimConfig) -> np.ndarray:
    """The (constant) pixel Jacobian of every stamp."""
    return pixel_jacobian(cfg.scale)


def render_chunk(cfg: SimConfig, start: int, stop: int, tmpdir: str) -> dict:
    """Render, preselect and save objects ``start..stop``; returns the truth rows."""
    truth, members = render_range(cfg, start, stop)
    ref = next(m for m in cfg.members if m.is_reference)
    a = members[ref.name]
    n = stop - start
    if cfg.preselect is not None:
        jac = np.broadcast_to(jacobian(cfg), (n, 2, 2))
        s2n, flags = measured_s2n(a.image, a.weight, jac, a.row0, a.col0)
    else:
        s2n, flags = np.full(n, np.nan), np.zeros(n, int)
    keep = preselect_mask(s2n, flags, cfg.preselect)
    arrays = {}
    for name, m in members.items():
        kept = m.subset(keep)
        arrays.update({f"{name}.{k}": getattr(kept, k) for k in ARRAYS})
        for row, val in zip(truth, m.model_s2n, strict=True):
            row[f"model_s2n.{name}"] = float(val)
    path = Path(tmpdir) / f"chunk_{start:010d}.npz"
    np.savez(path, ids=np.arange(start, stop)[keep], **arrays)
    for row, k, s in zip(truth, keep, s2n, strict=True):
        row["preselected"] = bool(k)
        row["s2n_presel"] = float(s)
    return {"start": start, "path": str(path), "n_kept": int(keep.sum()), "truth": truth}


def _render_range_task(r: tuple[int, int], cfg: SimConfig, tmpdir: str) -> dict:
    return render_chunk(cfg, r[0], r[1], tmpdir)


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(s, min(s + size, n)) for s in range(0, n, size)]


def auto_chunk_size(n: int, workers: int) -> int:
    """About 8 tasks per worker (load balance), 10..500 objects each (overhead, memory)."""
    return int(max(10, min(500, -(-n // (8 * max(workers, 1))))))


def generate(cfg: SimConfig, tmpdir: str | Path, workers: int = 1,
             chunk_size: int | None = None, progress: bool = True) -> list[dict]:
    """Render every chunk in parallel; results sorted by start index."""
    chunk_size = chunk_size or auto_chunk_size(cfg.n, workers)
    ranges = _chunks(cfg.n, chunk_size)
    bag = db.from_sequence(ranges, npartitions=max(len(ranges), 1))
    bag = bag.map(_render_range_task, cfg, str(tmpdir))
    # GalSim holds the GIL in much of its Python layer: processes, not threads
    scheduler = "synchronous" if workers <= 1 else "processes"
    kw = {} if workers <= 1 else {"num_workers": workers}
    if progress:
        from dask.diagnostics import ProgressBar

        with ProgressBar():
            results = dask.compute(bag, scheduler=scheduler, **kw)[0]
    else:
        results = dask.compute(bag, scheduler=scheduler, **kw)[0]
    return sorted(results, key=lambda r: r["start"])


def member_batch(cfg: SimConfig, data, name: str) -> StampBatch:
    """The StampBatch of one member from a saved chunk."""
    ids = data["ids"]
    return StampBatch.from_arrays(
        data[f"{name}.image"], data[f"{name}.weight"], data[f"{name}.psf"],
        jacobian=jacobian(cfg), row0=data[f"{name}.row0"], col0=data[f"{name}.col0"],
        bmask=data[f"{name}.bmask"], ids=ids, noise=data[f"{name}.noise"],
        patch=ids // cfg.patch_size,
    )


def truth_table(cfg: SimConfig, results: list[dict]) -> pd.DataFrame:
    """One row per (object, member), with the member's shear and MEDS row."""
    base = pd.DataFrame([row for r in results for row in r["truth"]])
    # row in the MEDS files: kept objects in index order (same for every member)
    meds_row = np.full(len(base), -1, dtype=np.int64)
    meds_row[base["preselected"].to_numpy()] = np.arange(int(base["preselected"].sum()))
    frames = []
    for m in cfg.members:
        df = base.drop(columns=[c for c in base.columns if c.startswith("model_s2n.")])
        df.insert(1, "group", df["id"].to_numpy())
        df.insert(2, "member", m.name)
        df["patch"] = df["id"] // cfg.patch_size
        df["sign"] = m.sign
        df["negate_noise"] = m.negate_noise
        df["rotate"] = m.rotate
        df["g1"] = m.sign * base["g1"]
        df["g2"] = m.sign * base["g2"]
        df["model_s2n"] = base[f"model_s2n.{m.name}"]
        df["meds_row"] = meds_row
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def run_sim(cfg: SimConfig, out: str | Path, workers: int = 1, chunk_size: int | None = None,
            zarr: bool = False, overwrite: bool = False, progress: bool = True,
            pixel_dtype: str = "f8") -> SimDescription:
    """Generate a simulation into ``out``: MEDS per member, truth.parquet, sim.json.

    Returns
    -------
    SimDescription
        What was written to ``sim.json``.
    """
    from mcalflow.io.meds_write import MEDSWriter

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "sim.json").exists() and not overwrite:
        raise FileExistsError(f"{out / 'sim.json'} exists; pass overwrite=True to replace it")
    tmp = out / f".chunks-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        results = generate(cfg, tmp, workers, chunk_size, progress)
        total = sum(r["n_kept"] for r in results)
        if total == 0:
            raise ValueError("no object passed the preselection; nothing to write")
        files = {}
        for m in cfg.members:
            files[m.name] = f"{m.name}.fits"
            meta = {"sim_kind": cfg.kind, "sim_seed": cfg.seed, "sim_member": m.name,
                    "sim_sign": m.sign, "sim_negate_noise": m.negate_noise,
                    "sim_rotate": m.rotate, "sim_noise_sigma": cfg.noise_sigma}
            with MEDSWriter(out / files[m.name], total, cfg.box_size,
                            (cfg.psf_size, cfg.psf_size), has_noise=True, has_bmask=True,
                            has_patch=True, pixel_dtype=pixel_dtype, metadata=meta,
                            overwrite=overwrite) as writer:
                offset = 0
                for r in results:
                    if r["n_kept"] == 0:
                        continue
                    with np.load(r["path"]) as data:
                        batch = member_batch(cfg, data, m.name)
                    writer.write(offset, batch)
                    if zarr:
                        _write_zarr(out / f"{m.name}.zarr", batch, append=offset > 0)
                    offset += len(batch)
        truth_table(cfg, results).to_parquet(out / "truth.parquet", index=False)
        desc = SimDescription(
            kind=cfg.kind, n=cfg.n, seed=cfg.seed,
            shear=None if cfg.shear is None else list(cfg.shear),
            noise_sigma=cfg.noise_sigma, members=cfg.members, options=cfg.to_dict(),
            n_written=total, files=files,
        )
        desc.write(out / "sim.json")
        return desc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_zarr(path: Path, batch: StampBatch, append: bool) -> None:
    from mcalflow.io.zarr_store import write_zarr

    write_zarr(path, batch, append=append, overwrite=not append)
