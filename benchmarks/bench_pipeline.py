"""End-to-end pipeline speed: MEDS in -> Parquet catalog + sums, on LocalCluster(2).

Prints, side by side in one process on the same MEDS file:
- the engine alone (``measure_batch`` in this process, one core),
- the pipeline on a LocalCluster of 1 and of 2 workers (read, measure, write, reduce),
and the parallel efficiency ``rate(2 workers) / (2 * rate(engine alone))``, plus the
peak worker memory sampled by ``distributed.diagnostics.MemorySampler``.

    python benchmarks/bench_pipeline.py --n 100000 --engine fourier

The MEDS file tiles a small set of simulated stamps with distinct ids (fixnoise draws
per id, so every object is measured afresh), which makes a 100k-object input cheap
to build.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time

import numpy as np

from mcalflow.config import MetacalConfig
from mcalflow.io import MEDSFile, MEDSWriter
from mcalflow.measurement import measure_batch
from mcalflow.pipeline import RunSpec, run_survey
from mcalflow.pipeline.cluster import dask_client
from mcalflow.stamps import StampBatch
from mcalflow.testing import exponential_batch


def make_meds(path: str, n: int, tile: int = 500, seed: int = 1) -> None:
    """A MEDS file of ``n`` objects: ``tile`` noisy exponentials repeated, new ids."""
    base = exponential_batch(tile, (0.02, 0.0), noise=2.0, seed=seed, ring=False)
    with MEDSWriter(path, n, base.stamp_shape[0], base.psf.shape[1:], has_noise=False,
                    has_bmask=False, has_patch=True, overwrite=True) as writer:
        for start in range(0, n, tile):
            k = min(tile, n - start)
            sub = base.subset(slice(0, k))
            ids = np.arange(start, start + k)
            writer.write(start, StampBatch.from_arrays(
                sub.image, sub.weight, sub.psf, jacobian=sub.jacobian, row0=sub.row0,
                col0=sub.col0, ids=ids, patch=ids % 100))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4000, help="objects in the pipeline runs")
    p.add_argument("--n-engine", type=int, default=400, help="objects for the engine alone")
    p.add_argument("--engine", default="galsim")
    p.add_argument("--batch-size", type=int, default=200)
    args = p.parse_args()

    cfg = MetacalConfig(engine=args.engine, seed=2)
    tmp = tempfile.mkdtemp(prefix="mcalflow-bench-")
    try:
        meds = os.path.join(tmp, "bench.fits")
        t0 = time.perf_counter()
        make_meds(meds, args.n)
        print(f"built {args.n}-object MEDS in {time.perf_counter() - t0:.1f} s")

        batch = MEDSFile(meds).read_batch(0, min(args.n_engine, args.n))
        measure_batch(batch.subset(slice(0, 8)), cfg)  # compile numba kernels
        best = np.inf
        for _ in range(3):  # best of 3: the box is shared and noisy
            t0 = time.perf_counter()
            measure_batch(batch, cfg)
            best = min(best, time.perf_counter() - t0)
        engine_rate = len(batch) / best

        rows = [("engine alone, 1 process", len(batch), engine_rate, np.nan, np.nan)]
        for workers in (1, 2):
            out = os.path.join(tmp, f"run{workers}")
            spec = RunSpec(inputs=[meds], out=out, config=cfg, batch_size=args.batch_size)
            with dask_client(workers=workers, quiet=True) as client:
                from distributed.diagnostics import MemorySampler

                sampler = MemorySampler()
                with sampler.sample("run", measure="process", interval=0.5):
                    summary = run_survey(spec, client=client, progress=False).summary
                peak = sampler.to_pandas()["run"].max() / workers / 2**20
            rows.append((f"pipeline, LocalCluster({workers})", args.n,
                         summary["objects_per_second"], peak,
                         summary["objects_per_second"] / (workers * engine_rate)))
            shutil.rmtree(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"\nengine={args.engine}, 5 types + fixnoise + am, 48x48 stamps, "
          f"batch size {args.batch_size}")
    print(f"{'run':<30}{'objects':>9}{'obj/s':>10}{'ms/obj':>9}{'peak MiB/worker':>17}"
          f"{'efficiency':>12}")
    for name, n, rate, peak, eff in rows:
        print(f"{name:<30}{n:>9d}{rate:10.1f}{1e3 / rate:9.2f}{peak:17.0f}{eff:12.2f}")


if __name__ == "__main__":
    main()
