"""Fixed costs of a small run: where the README main job's run step spends its time.

    python benchmarks/bench_startup.py [--sim sims/bdk] [--repeat 3] [--timeline 0.25]

Runs, side by side in one session: ``mcalflow run SIM --paired`` end to end as a
subprocess (wall time, warm numba cache), the same steps in this process with a time
mark after each (the workers' server started, imports, cluster start in the
background, headers, driver warm-up, layout check and plan, measuring, outputs, cluster
close), and the engine alone
(``measure_batch`` on one core) on the same objects. The ideal is the measuring time at
the engine rate on the cluster's workers; the target is a run step within 2x of it.
The simulation is made with the README's ``mcalflow sim`` command when absent.
``--timeline SECONDS``: one more ``mcalflow run``, with the CPU of each of its processes
(driver, workers' server, workers) sampled every 20 ms and printed per bin of SECONDS:
which cores are busy with what, and when one is idle.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

T0 = time.perf_counter()


def phases(sim: str, out: str, workers: int) -> tuple[list[tuple[str, float]], int]:
    """The CLI's steps in this process, with a mark after each (seconds since start)."""
    marks = []

    def mark(name):
        marks.append((name, time.perf_counter()))

    start = time.perf_counter()
    from mcalflow.pipeline.cluster import StartingClient, start_worker_server, workers_fork

    # as `mcalflow run`: the workers' server imports and loads the run's kernels meanwhile
    server_warms = start_worker_server(warm={"inputs": [sim], "paired": True, "config": None,
                                             "overrides": {}, "quiet": True})
    mark("worker server started")
    from mcalflow.pipeline.spec import RunSpec, load_config

    mark("imports (cluster, spec)")
    config, run = load_config(None, {})
    spec = RunSpec(inputs=[sim], out=out, config=config, cuts=tuple(run["cuts"]),
                   npatch=run["npatch"], batch_size=run["batch_size"], paired=True,
                   overwrite=True)
    server_warmed = server_warms and workers_fork()  # before the cluster's thread, as the CLI
    with StartingClient(workers=workers, quiet=True) as starting:
        mark("cluster start begun")
        from mcalflow.pipeline.plan import open_inputs, plan_run
        from mcalflow.pipeline.report import format_summary
        from mcalflow.pipeline.run import run_survey

        mark("imports (pipeline)")
        opened = open_inputs(spec)
        mark("headers")
        if not server_warmed:
            from mcalflow.pipeline.warmup import warm_kernels

            path, source = next(iter(opened.sources.items()))
            warm_kernels(path, config, source=source, quiet=True)
        mark("driver warm-up (without a server)")
        from mcalflow.pipeline.report import prefetch_figure_modules

        prefetch_figure_modules()  # as the CLI: while the server loads the kernels
        client = starting.result()
        mark("wait for cluster")
        plan = plan_run(spec, client=client, opened=opened)
        mark("layout check, plan")
        import mcalflow.pipeline.run as run_module

        write = run_module.write_outputs

        def timed_write(*args, **kwargs):
            mark("measuring")
            result = write(*args, **kwargs)
            mark("sums.nc, figure, summary.json")
            return result

        run_module.write_outputs = timed_write
        try:
            result = run_survey(spec, client=client, progress=False, plan=plan,
                                after_measuring=starting.close_in_background,
                                warm=not server_warmed)
        finally:
            run_module.write_outputs = write
        format_summary(result.sums, plan.shear)
    mark("cluster close (the rest of it)")
    out_marks, prev = [], start
    for name, t in marks:
        out_marks.append((name, t - prev))
        prev = t
    return out_marks, plan.n_objects


def cpu_timeline(cmd: list[str], bin_seconds: float) -> tuple[list, list, float]:
    """Run ``cmd``, sampling the CPU seconds of it and every descendant every 20 ms.

    Returns ``(names, rows, wall)``: the processes' command lines (in the order they
    appeared), per bin ``(start, [cores used by each process])``, and the wall time.
    """
    import psutil  # Dask's own dependency

    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    root = psutil.Process(proc.pid)
    seen: dict[int, psutil.Process] = {}
    names: dict[int, str] = {}
    used: dict[int, dict[int, float]] = {}  # bin -> pid -> CPU seconds in it
    last: dict[int, float] = {}
    while proc.poll() is None:
        b = int((time.perf_counter() - t0) / bin_seconds)
        try:
            family = [root, *root.children(recursive=True)]
        except psutil.Error:
            break
        for p in family:
            try:
                if p.pid not in seen:
                    seen[p.pid] = p
                    names[p.pid] = " ".join(p.cmdline())
                times = seen[p.pid].cpu_times()
            except psutil.Error:
                continue
            now = times.user + times.system
            used.setdefault(b, {})
            used[b][p.pid] = used[b].get(p.pid, 0.0) + now - last.get(p.pid, 0.0)
            last[p.pid] = now
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    pids = list(names)
    rows = [(b * bin_seconds, [used.get(b, {}).get(pid, 0.0) / bin_seconds for pid in pids])
            for b in range(int(wall / bin_seconds) + 1)]
    return [names[pid] for pid in pids], rows, wall


def print_timeline(names: list, rows: list, wall: float) -> None:
    print("\nCPU of each process (cores), one `mcalflow run`:")
    for i, name in enumerate(names):
        print(f"  P{i}: {name[:100]}")
    print("    s " + " ".join(f"{'P' + str(i):>5}" for i in range(len(names))) + "  total")
    for start, cores in rows:
        print(f"{start:5.2f} " + " ".join(f"{c:5.2f}" for c in cores) + f"  {sum(cores):5.2f}")
    print(f"wall {wall:.2f} s")


def engine_rate(sim: str, n: int = 500) -> float:
    """Objects/s of ``measure_batch`` on one core on the simulation's first objects."""
    from mcalflow.config import MetacalConfig
    from mcalflow.io import open_input
    from mcalflow.measurement import measure_batch
    from mcalflow.pipeline.plan import resolve_inputs
    from mcalflow.pipeline.spec import RunSpec

    spec = RunSpec(inputs=[sim], out=tempfile.gettempdir(), config=MetacalConfig(),
                   paired=True)
    src = open_input(resolve_inputs(spec)[0][0])
    batch = src.read_batch(0, min(n, len(src)))
    measure_batch(batch, MetacalConfig())
    t = time.perf_counter()
    measure_batch(batch, MetacalConfig())
    return len(batch) / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim", default="sims/bdk")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--timeline", type=float, default=None, metavar="SECONDS",
                   help="also print each process's CPU over one run, in bins of SECONDS")
    args = p.parse_args()
    exe = os.path.join(os.path.dirname(sys.executable), "mcalflow")
    if not os.path.exists(os.path.join(args.sim, "sim.json")):
        subprocess.run([exe, "sim", "bdk", "--n", "1000", "--shear", "0.02", "0", "--paired",
                        "--negate-noise", "--seed", "1", "--out", args.sim, "--overwrite",
                        "--quiet", "--workers", "2"], check=True)
    work = tempfile.mkdtemp(prefix="mcalflow-startup-")
    try:
        walls, measuring = [], []
        for i in range(args.repeat + 1):  # the first warms the numba cache and the disk
            t = time.perf_counter()
            subprocess.run([exe, "run", args.sim, "--paired", "--out", f"{work}/cli",
                            "--workers", str(args.workers), "--overwrite", "--no-progress"],
                           check=True, capture_output=True)
            if i:
                walls.append(time.perf_counter() - t)
                with open(f"{work}/cli/summary.json") as f:
                    measuring.append(json.load(f)["seconds"])  # what the run prints
        timeline = None
        if args.timeline:
            timeline = cpu_timeline([exe, "run", args.sim, "--paired", "--out",
                                     f"{work}/timeline", "--workers", str(args.workers),
                                     "--overwrite", "--no-progress"], args.timeline)
        marks, n = phases(args.sim, f"{work}/inproc", args.workers)
        rate = engine_rate(args.sim)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ideal = n / (args.workers * rate)
    print(f"{'step (in this process)':34s} seconds")
    for name, sec in marks:
        print(f"{name:34s} {sec:7.2f}")
    print(f"{'total':34s} {sum(s for _, s in marks):7.2f}")
    print(f"\n`mcalflow run` wall, warm: {' '.join(f'{w:.2f}' for w in walls)} s "
          f"(best {min(walls):.2f})")
    ratios = " ".join(f"{w / m:.2f}" for w, m in zip(walls, measuring, strict=True))
    print(f"its measuring, as it prints it: {' '.join(f'{m:.2f}' for m in measuring)} s; "
          f"wall / measuring: {ratios} (target <= 2)")
    print(f"engine alone {rate:.0f} objects/s/core; {n} objects on {args.workers} workers "
          f"ideally {ideal:.2f} s; run step / ideal = {min(walls) / ideal:.2f}")
    if timeline is not None:
        print_timeline(*timeline)


if __name__ == "__main__":
    main()
