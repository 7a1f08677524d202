"""A/B of ``measure_batch`` (or the engine alone) against another revision, in one process.

The machine is shared and its speed moves by up to 1.7x within minutes, so two versions
are only comparable side by side: this script exports ``src/mcalflow`` of ``--rev`` (git
archive) into a scratch directory as the package ``mcalflow_ab`` (its imports renamed),
builds the rows of :mod:`bench_engine` once with the current code, and times both
versions on the same stamps in interleaved rounds. It prints each row's best time of
both, the per-round ratio (new / old: min-max, median) and the largest difference of the
shapes they measure. The exported copy compiles its numba kernels on first use (~1 min).

Run from the repository::

    python benchmarks/bench_ab.py --rev b9d8105                 # realistic rows
    python benchmarks/bench_ab.py --rev HEAD~1 --rows axis --engine-only
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import io
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_engine as be  # noqa: E402

from mcalflow.config import MetacalConfig  # noqa: E402
from mcalflow.measurement import measure_batch  # noqa: E402
from mcalflow.metacal import engine_fourier, make_kernels, psf_moments  # noqa: E402
from mcalflow.metacal.fixnoise import fixnoise_fields  # noqa: E402

ALIAS = "mcalflow_ab"


def export_revision(rev: str, dest: Path) -> None:
    """``src/mcalflow`` of ``rev`` as the package :data:`ALIAS` under ``dest``."""
    root = Path(__file__).resolve().parents[1]
    blob = subprocess.run(["git", "-C", str(root), "archive", rev, "src/mcalflow"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")
    pkg = dest / ALIAS
    (dest / "src" / "mcalflow").rename(pkg)
    word = re.compile(r"\bmcalflow\b")
    for path in pkg.rglob("*.py"):
        path.write_text(word.sub(ALIAS, path.read_text()))


def rows(kind: str, n: int) -> dict:
    """The stamps of each row (current code): realistic and/or axis-aligned."""
    out = {}
    if kind in ("realistic", "all"):
        for label, angle, g, psf in be.REAL_GEOMETRIES:
            out[label] = be.make_real_batch(n, angle, g, psf)
    if kind in ("axis", "all"):
        out["axis-aligned 48x48, Moffat"] = be.make_batch(n)
    return out


def as_old(old, batch):
    """The same stamps as the other revision's StampBatch."""
    fields = {f: getattr(batch, f) for f in ("jacobian", "row0", "col0", "psf_row0",
                                             "psf_col0", "ids", "noise", "bmask")
              if getattr(batch, f, None) is not None}
    return old.stamps.StampBatch.from_arrays(batch.image, batch.weight, batch.psf, **fields)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rev", required=True, help="the other revision (git)")
    ap.add_argument("--rows", default="realistic", choices=("realistic", "axis", "all"))
    ap.add_argument("--n", type=int, default=256, help="objects per row")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--engine-only", action="store_true",
                    help="time metacal_fourier alone (inputs prepared outside)")
    args = ap.parse_args(argv)

    scratch = Path(tempfile.mkdtemp(prefix="mcalflow-ab-"))
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)
    export_revision(args.rev, scratch)
    sys.path.insert(0, str(scratch))
    old = importlib.import_module(ALIAS)
    for sub in ("config", "stamps", "measurement", "metacal.engine_fourier"):
        importlib.import_module(f"{ALIAS}.{sub}")
    cfg = MetacalConfig(kernel="fitgauss", engine="fourier")
    ocfg = old.config.MetacalConfig(kernel="fitgauss", engine="fourier")
    what = "engine (metacal_fourier)" if args.engine_only else "measure_batch"
    print(f"# {what}: this checkout (new) against {args.rev} (old), {args.n} objects per "
          f"row, best of {args.rounds} interleaved rounds, CPU time of one core")
    print(f"{'row':40s} {'old ms':>8s} {'new ms':>8s} {'new/old per round':>18s} "
          f"{'median':>7s} {'max |de|':>9s}")
    for label, batch in rows(args.rows, args.n).items():
        compare(label, batch, old, cfg, ocfg, args.rounds, args.engine_only)


def compare(label: str, batch, old, cfg: MetacalConfig, ocfg, rounds: int,
            engine_only: bool) -> None:
    """Time both versions on ``batch`` in interleaved rounds and print the row."""
    obatch = as_old(old, batch)
    if engine_only:
        pm = psf_moments(batch.psf, batch.jacobian, batch.psf_row0, batch.psf_col0)
        kern = make_kernels(cfg.kernel, batch.psf, batch.jacobian, batch.psf_row0,
                            batch.psf_col0, cfg.step, psf_mom=pm)
        noise = fixnoise_fields(batch.weight, batch.ids, cfg.seed, batch.noise)
        okern = old.metacal.kernels.Kernels(
            **{f: getattr(kern, f) for f in kern.__dataclass_fields__})
        calls = {"new": lambda: engine_fourier.metacal_fourier(batch, kern, cfg, noise)[0],
                 "old": lambda: old.metacal.engine_fourier.metacal_fourier(
                     obatch, okern, ocfg, noise)[0]}
    else:
        calls = {"new": lambda: measure_batch(batch, cfg),
                 "old": lambda: old.measurement.measure_batch(obatch, ocfg)}
    results = {name: fn() for name, fn in calls.items()}  # compile / warm up
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, fn in calls.items():
            t0 = time.process_time()
            fn()
            times[name].append(time.process_time() - t0)
    ratio = np.array(times["new"]) / np.array(times["old"])
    if engine_only:
        de = float(np.abs(results["new"] - results["old"]).max())
    else:
        de = max(float(np.nanmax(np.abs(np.asarray(results["new"][c])
                                        - np.asarray(results["old"][c]))))
                 for c in results["new"].column_names if c.startswith(("e1_", "e2_")))
    print(f"{label:40s} {1e3 * min(times['old']) / len(batch):8.3f} "
          f"{1e3 * min(times['new']) / len(batch):8.3f} "
          f"{ratio.min():8.2f}-{ratio.max():.2f}      {np.median(ratio):7.3f} {de:9.1e}",
          flush=True)

if __name__ == "__main__":
    main()
