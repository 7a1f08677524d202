"""Survey scale: planning cost and driver memory against N, and throughput at 1e4-1e6.

Two tables, each row measured in a fresh subprocess (so peak RSS is that of one
driver doing one thing):

    python benchmarks/bench_scale.py plan [--max 1e9]
    python benchmarks/bench_scale.py throughput [--max 1e6] [--results FILE]

``plan``: ``plan_run`` (read headers and fingerprint every input, check MEDS layouts,
cut tasks, patches, write run.json) for 1e6 ... 1e9 objects as inputs of 50 000
objects: a synthetic input type (no pixels, the planner alone), and real MEDS files
(symbolic links to one file of 50 000 tiny stamps, so 1e9 objects fit on a disk; the
page cache holds it, so a cold parallel filesystem costs more per header). For MEDS the
driver reads the headers and the layouts are checked on LocalCluster(2) (``--check
local``), or on the driver (``--check driver``, what planning cost before). Prints the
driver's seconds, the layout-check wave's seconds, and the driver's peak RSS.

``throughput``: ``mcalflow run``'s pipeline on LocalCluster(2) at 1e4, 1e5, 1e6 objects
(the inputs are symbolic links to one tiled MEDS file of 1e4 objects, so disk stays
small; ids repeat across links, which the pipeline does not mind) against the engine
alone (``measure_batch`` in this process, one core, the mean over the base file's 1e4
objects: :data:`REFERENCE_OBJECTS`) in the same run, before and after the
pipeline (their mean is used; both are printed): objects/s,
efficiency = rate / (2 x engine rate), and against two engine processes run at once
(what two cores of this machine give together, which on a virtual machine can be less
than twice one), driver peak RSS, tasks, and the CPU seconds per
object of the workers and of the driver against the engine's (CPU efficiency = engine
CPU / (workers + driver CPU) per object: what the pipeline costs beyond measuring,
readable on a shared machine where wall-clock rates are not), and the in-run efficiency
(the CPU seconds the workers spent in ``measure_batch`` during the run / (2 x wall): the
share of the two cores the run measured with, free of the engine's speed measured at
another moment). Each finished row is
appended to ``--results`` so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

PER_INPUT = 50_000
HERE = os.path.dirname(os.path.abspath(__file__))


class SyntheticStamps:
    """An input of ``n`` objects with no pixels: enough for the planner (len, name,
    patches, fingerprint); ``read_batch`` is never called by a plan."""

    def __init__(self, name: str, n: int):
        self._name, self._n = name, n

    @property
    def name(self) -> str:
        return self._name

    def __len__(self) -> int:
        return self._n

    @property
    def has_patch(self) -> bool:
        return True

    def positions(self, rows=None):
        return None, None, True

    def fingerprint(self) -> dict:
        return {"size": self._n, "mtime_ns": 0, "hash": self._name}

    def read_batch(self, start, stop):  # pragma: no cover - planning only
        raise NotImplementedError


def write_header_meds(path: str, n: int, box: int = 8) -> None:
    """A valid MEDS file of ``n`` tiny zero stamps (the object_data is real)."""
    import fitsio

    from mcalflow.io import meds_layout as L

    od = np.zeros(n, dtype=L.object_data_dtype(1))
    od["id"] = np.arange(n)
    od["box_size"] = box
    od["ncutout"] = 1
    od["start_row"][:, 0] = np.arange(n) * box * box
    od["psf_start_row"][:, 0] = np.arange(n) * box * box
    for name in ("psf_box_size", "psf_row_size", "psf_col_size"):
        od[name][:, 0] = box
    for name in ("cutout_row", "cutout_col", "psf_cutout_row", "psf_cutout_col"):
        od[name][:, 0] = (box - 1) / 2
    od["dudcol"][:, 0] = od["dvdrow"][:, 0] = 0.263
    pix = np.zeros(n * box * box, dtype="f4")
    with fitsio.FITS(path, "rw", clobber=True) as f:
        f.write(od, extname=L.OBJECT_DATA)
        for ext in (L.IMAGE, L.WEIGHT, L.PSF):
            f.write(pix, extname=ext)


def peak_rss_mb() -> float:
    """This process's peak resident memory in MiB, since it started its program.

    Linux's ``ru_maxrss`` survives fork and exec: a child started by a process that once
    held 450 MB reports at least 450 MB (every row of this benchmark's throughput table
    read 457.5 MB until session 10, the parent's peak from timing the engine). The high
    water mark of the process's own address space (``VmHWM``) starts afresh at exec.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024  # kB -> MiB
    except OSError:
        pass
    import resource  # elsewhere: an upper bound (see above)

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _plan_child(kind: str, n_inputs: int, work: str, check: str) -> dict:
    """Run in a subprocess: plan ``n_inputs`` inputs, report times and peak RSS."""
    import contextlib

    from mcalflow.config import MetacalConfig
    from mcalflow.pipeline import RunSpec, plan_run
    from mcalflow.pipeline.cluster import dask_client
    from mcalflow.pipeline.plan import check_layouts, open_inputs

    if kind == "synthetic":
        inputs = [SyntheticStamps(f"synth{i:05d}", PER_INPUT) for i in range(n_inputs)]
    else:
        src = os.path.join(work, "meds")
        inputs = [os.path.join(src, f"in{i:05d}.fits") for i in range(n_inputs)]
    out = tempfile.mkdtemp(dir=work, prefix="plan-")
    spec = RunSpec(inputs=inputs, out=out, config=MetacalConfig(), batch_size=500)
    local = kind == "meds" and check == "local"
    with dask_client(workers=2, quiet=True) if local else contextlib.nullcontext() as client:
        t0 = time.perf_counter()
        opened = open_inputs(spec)  # the driver: headers, fingerprints
        t1 = time.perf_counter()
        checked = check_layouts(opened.sources, client)  # workers (or the driver)
        t2 = time.perf_counter()
        opened = type(opened)(checked, opened.fingerprints, opened.halves, opened.shear)
        plan = plan_run(spec, opened=opened)  # tasks, patches, run.json
        t3 = time.perf_counter()
    rss = peak_rss_mb()
    return {"kind": kind, "check": check if kind == "meds" else "-", "objects": plan.n_objects,
            "inputs": n_inputs, "parts": plan.n_parts, "tasks": len(plan.tasks),
            "driver_seconds": (t1 - t0) + (t3 - t2), "check_seconds": t2 - t1,
            "peak_rss_mb": rss,
            "run_json_kb": os.path.getsize(os.path.join(out, "run.json")) / 1024}


def plan_table(max_n: float, work: str, check: str, results: str) -> None:
    meds = os.path.join(work, "meds")
    os.makedirs(meds, exist_ok=True)
    template = os.path.join(work, "header_template.fits")
    if not os.path.exists(template):
        write_header_meds(template, PER_INPUT)
    done = []
    if os.path.exists(results):
        with open(results) as fh:
            done = [json.loads(line) for line in fh]
    sizes = [int(10**k) for k in range(6, 10) if 10**k <= max_n]
    for kind in ("synthetic", "meds"):
        for n in sizes:
            key = {"kind": kind, "objects": n, "check": check if kind == "meds" else "-"}
            old = [r for r in done if all(r[k] == v for k, v in key.items())]
            if old:
                print(_fmt_plan(old[0]) + "  (from " + results + ")", flush=True)
                continue
            n_inputs = n // PER_INPUT
            if kind == "meds":
                for i in range(n_inputs):
                    path = os.path.join(meds, f"in{i:05d}.fits")
                    if not os.path.lexists(path):
                        os.symlink(template, path)
            code = f"import sys, json; sys.path.insert(0, {HERE!r}); import bench_scale as b; " \
                   f"print(json.dumps(b._plan_child({kind!r}, {n_inputs}, {work!r}, {check!r})))"
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True).stdout
            row = json.loads(out.strip().splitlines()[-1])
            with open(results, "a") as fh:
                fh.write(json.dumps(row) + "\n")
            print(_fmt_plan(row), flush=True)


def _fmt_plan(r: dict) -> str:
    return (f"{r['kind']:>10} {r['objects']:>8.0e} objects {r['inputs']:>6} inputs "
            f"{r['parts']:>9} parts {r['tasks']:>5} tasks  driver {r['driver_seconds']:7.2f} s  "
            f"layout check ({r['check']}) {r['check_seconds']:7.2f} s  "
            f"peak RSS {r['peak_rss_mb']:6.0f} MB  run.json {r['run_json_kb']:6.0f} kB")


#: CPU seconds the task threads of this worker spent in ``measure_batch`` (:func:`_count`)
MEASURING = {"seconds": 0.0}


def _count_measuring() -> None:
    """In a worker: time every ``measure_batch`` call (thread CPU) into :data:`MEASURING`."""
    import functools

    import mcalflow.measurement as m

    inner = m.measure_batch

    @functools.wraps(inner)
    def timed(*args, **kwargs):
        t0 = time.thread_time()
        try:
            return inner(*args, **kwargs)
        finally:
            MEASURING["seconds"] += time.thread_time() - t0

    m.measure_batch = timed  # graph.run_part imports it at call time


def _measuring_seconds() -> float:
    return MEASURING["seconds"]


def _throughput_child(n_links: int, work: str) -> dict:
    """Run in a subprocess: the pipeline on LocalCluster(2) over ``n_links`` inputs."""
    from mcalflow.config import MetacalConfig
    from mcalflow.pipeline import RunSpec, plan_run, run_survey
    from mcalflow.pipeline.cluster import dask_client, start_worker_server

    inputs = [os.path.join(work, "links", f"in{i:04d}.fits") for i in range(n_links)]
    out = tempfile.mkdtemp(dir=work, prefix="run-")
    # as `mcalflow run` does: the workers fork from a server that loaded the run's kernels
    start_worker_server(warm={"inputs": inputs[:1], "paired": False, "config": None,
                              "overrides": {"seed": 2, "batch_size": 500}, "quiet": True})
    spec = RunSpec(inputs=inputs, out=out, config=MetacalConfig(seed=2), batch_size=500)
    with dask_client(workers=2, quiet=True) as client:
        client.run(sys.path.insert, 0, HERE)
        client.run(_count_measuring)
        worker_cpu0 = sum(client.run(time.process_time).values())
        t0, cpu0 = time.perf_counter(), time.process_time()
        plan = plan_run(spec, client=client)
        result = run_survey(spec, client=client, progress=False, plan=plan)
        seconds, driver_cpu = time.perf_counter() - t0, time.process_time() - cpu0
        worker_cpu = sum(client.run(time.process_time).values()) - worker_cpu0
        measuring = sum(client.run(_measuring_seconds).values())
    rss = peak_rss_mb()
    return {"objects": plan.n_objects, "tasks": len(plan.tasks), "seconds": seconds,
            "rate": plan.n_objects / seconds, "peak_rss_mb": rss,
            "worker_cpu_ms": 1e3 * worker_cpu / plan.n_objects,
            "driver_cpu_ms": 1e3 * driver_cpu / plan.n_objects,
            "measuring_share": measuring / (2 * seconds),
            "flagged": result.summary["flag_counts"]["flagged"]}


#: objects of the engine-alone reference: the whole base file, once, ~10 s per core. The
#: best of short repeats is the machine's best moment, not its average over a run: on
#: 2026-12-23 consecutive 1000-object blocks took 0.83-1.24 ms/object, and the best of 3
#: such blocks put the engine 10-20% above the rate it kept for minutes
REFERENCE_OBJECTS = 10_000


def engine_rate(path: str, n: int = REFERENCE_OBJECTS, batch: int = 500, repeats: int = 1,
                wait: bool = False) -> tuple:
    """Objects/s of ``measure_batch`` in this process on one core (best of ``repeats``;
    with one repeat, the mean over ``n`` objects), and its CPU milliseconds per object
    (best of ``repeats``); ``wait``: once the kernels are loaded, print ``ready`` and
    wait for a line on stdin before timing."""
    from mcalflow.config import MetacalConfig
    from mcalflow.io import MEDSFile
    from mcalflow.measurement import measure_batch

    src, cfg = MEDSFile(path), MetacalConfig(seed=2)
    batches = [src.read_batch(s, min(n, s + batch)) for s in range(0, n, batch)]
    measure_batch(batches[0], cfg)  # compile / load kernels
    if wait:
        print("ready", flush=True)
        sys.stdin.readline()
    best = best_cpu = np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for b in batches:
            measure_batch(b, cfg)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return n / best, 1e3 * best_cpu / n


def concurrent_engine_rate(path: str, procs: int = 2) -> float:
    """Objects/s of ``procs`` processes running :func:`engine_rate` at the same time, each
    on its own core: what the machine's cores give together (on a virtual machine two
    vCPUs need not run two processes at twice the speed of one)."""
    code = (f"import sys, json; sys.path.insert(0, {HERE!r}); import bench_scale as b; "
            f"print(json.dumps(b.engine_rate({path!r}, wait=True)))")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    children = [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, env=env)
                for _ in range(procs)]
    # timed together: each starts once all have loaded their kernels (the imports and
    # loading take different times, and a repeat run alone would be the faster one)
    for c in children:
        assert c.stdout.readline().strip() == "ready"
    for c in children:
        c.stdin.write("go\n")
        c.stdin.flush()
    rates = [json.loads(c.communicate()[0].strip().splitlines()[-1])[0] for c in children]
    return float(sum(rates))


def throughput_table(max_n: float, work: str, results: str) -> None:
    sys.path.insert(0, HERE)
    from bench_pipeline import make_meds

    base = os.path.join(work, "base.fits")
    if not os.path.exists(base):
        make_meds(base, 10_000)
    links = os.path.join(work, "links")
    os.makedirs(links, exist_ok=True)
    done = {}
    if os.path.exists(results):
        with open(results) as fh:
            done = {r["objects"]: r for r in map(json.loads, fh)}
    for n in (int(10**k) for k in range(4, 7) if 10**k <= max_n):
        if n in done:
            print(_fmt_tp(done[n]) + "  (from " + results + ")", flush=True)
            continue
        n_links = n // 10_000
        for i in range(n_links):
            link = os.path.join(links, f"in{i:04d}.fits")
            if not os.path.exists(link):
                os.symlink(base, link)
        # the engine before and after the run: on a shared virtual machine one measurement
        # of it can be 30% off the next, so each row says how far apart the two were
        before = engine_rate(base), concurrent_engine_rate(base)
        code = f"import sys, json; sys.path.insert(0, {HERE!r}); import bench_scale as b; " \
               f"print(json.dumps(b._throughput_child({n_links}, {work!r})))"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True).stdout
        after = engine_rate(base), concurrent_engine_rate(base)
        row = json.loads(out.strip().splitlines()[-1])
        single = float(np.mean([before[0][0], after[0][0]]))
        single_cpu = float(np.mean([before[0][1], after[0][1]]))
        pair = float(np.mean([before[1], after[1]]))
        row.update(engine_rate=single, efficiency=row["rate"] / (2 * single),
                   engine_rates=[before[0][0], after[0][0]],
                   engine_pair_rates=[before[1], after[1]],
                   engine_pair_rate=pair, pair_efficiency=row["rate"] / pair,
                   engine_cpu_ms=single_cpu,
                   cpu_efficiency=single_cpu / (row["worker_cpu_ms"] + row["driver_cpu_ms"]))
        with open(results, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        print(_fmt_tp(row), flush=True)


def _fmt_tp(r: dict) -> str:
    pair = (f"  two engines at once {r['engine_pair_rate']:6.0f} obj/s (efficiency against "
            f"them {r['pair_efficiency']:.2f})" if "engine_pair_rate" in r else "")
    cpu = (f"  CPU ms/object: workers {r['worker_cpu_ms']:.3f} driver {r['driver_cpu_ms']:.3f} "
           f"engine {r['engine_cpu_ms']:.3f} (CPU efficiency {r['cpu_efficiency']:.2f})"
           if "cpu_efficiency" in r else "")
    if "engine_rates" in r:
        pair += (f"  (engine before/after the run: {r['engine_rates'][0]:.0f}/"
                 f"{r['engine_rates'][1]:.0f} alone, {r['engine_pair_rates'][0]:.0f}/"
                 f"{r['engine_pair_rates'][1]:.0f} two at once)")
    if "measuring_share" in r:
        cpu += (f"  in-run efficiency {r['measuring_share']:.2f} (the workers' CPU in "
                "measure_batch / (2 x wall))")
    return (f"{r['objects']:>9.0e} objects {r['tasks']:>5} tasks  {r['seconds']:8.1f} s  "
            f"{r['rate']:7.0f} obj/s  engine alone {r['engine_rate']:6.0f} obj/s/core  "
            f"efficiency {r['efficiency']:.2f}  driver peak RSS {r['peak_rss_mb']:6.0f} MB"
            + pair + cpu)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("plan", "throughput"))
    p.add_argument("--max", type=float, default=None, help="largest N (default 1e9 / 1e6)")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "mcalflow-scale"),
                   help="scratch directory (kept between runs: files are reused)")
    p.add_argument("--results", default=None, help="rows (JSON lines) to resume from")
    p.add_argument("--check", choices=("local", "driver"), default="local",
                   help="plan: where MEDS layouts are checked (LocalCluster(2) or the driver)")
    args = p.parse_args()
    os.makedirs(args.work, exist_ok=True)
    if args.what == "plan":
        plan_table(args.max or 1e9, args.work, args.check,
                   args.results or os.path.join(args.work, "plan.jsonl"))
    else:
        throughput_table(args.max or 1e6, args.work,
                         args.results or os.path.join(args.work, "throughput.jsonl"))


if __name__ == "__main__":
    main()
