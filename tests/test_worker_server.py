"""LocalCluster workers fork from one server that imported their modules; the console
script exits without the interpreter's teardown; the parser imports nothing heavy.

Each check runs in a fresh interpreter: the worker server belongs to its process and
keeps the environment of its first start, which this test process's earlier tests set.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

from mcalflow.pipeline.cluster import WORKER_START, user_unset, worker_environ

# what a driver sees of its workers: who started them, their environment, whether the
# kernels were loaded before any task ran
PROBE = textwrap.dedent("""
    import json, os, sys
    from mcalflow.pipeline.cluster import dask_client, start_worker_server, worker_environ

    def seen(client):
        def probe():
            from mcalflow.measure.am_nb import admom_batch
            return {"ppid": os.getppid(), "probe": os.environ.get("MCALFLOW_PROBE"),
                    "added": {k: os.environ.get(k) for k in worker_environ()},
                    "graph": "mcalflow.pipeline.graph" in sys.modules,
                    "kernels": len(admom_batch.signatures), "hash": hash("mcalflow")}
        return list(client.run(probe).values())

    def main():
        out = {"driver": os.getpid(), "started": start_worker_server(warm=True)}
        with dask_client(workers=2, quiet=True) as client:
            out["forked"] = seen(client)
        with dask_client(workers=1, quiet=True) as client:  # the server serves again
            out["forked_again"] = seen(client)
        from mcalflow.pipeline import cluster
        stamp = cluster._code_stamp
        cluster._code_stamp = lambda: stamp()[1:]  # as if a source file were removed
        out["same_code"] = start_worker_server()
        with dask_client(workers=1, quiet=True) as client:
            out["changed_code"] = seen(client)
        cluster._code_stamp = stamp
        os.environ["MCALFLOW_PROBE"] = "changed"
        out["same_environment"] = start_worker_server()
        with dask_client(workers=1, quiet=True) as client:
            out["changed_env"] = seen(client)
        print("PROBE", json.dumps(out))

    if __name__ == "__main__":
        main()
""")


def _python(args, **kwargs):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True,
                          timeout=600, **kwargs)


def test_local_workers_fork_from_one_server_with_the_kernels_loaded(tmp_path):
    script = tmp_path / "probe.py"  # a file: workers re-import the driver's main module
    script.write_text(PROBE)
    proc = _python([str(script)], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("PROBE", 1)[1])
    driver = out["driver"]
    added = worker_environ()  # Dask's thread counts of 1 and the malloc settings
    assert added["OMP_NUM_THREADS"] == "1" and "MALLOC_TRIM_THRESHOLD_" in added
    assert added["PYTHONHASHSEED"] == "6640"  # as Dask's nanny: the same hashes everywhere

    forked = out["forked"]
    assert out["started"] is True
    parents = {w["ppid"] for w in forked}
    assert len(parents) == 1 and driver not in parents  # both forked by one server
    for w in forked:
        assert w["graph"] and w["kernels"] > 0  # imported and loaded before any task
        assert w["added"] == added  # the server was started with them

    (again,) = out["forked_again"]
    assert again["ppid"] in parents
    # once mcalflow's files change, workers spawn (and import them) instead of forking
    # from a server that holds the old modules
    assert out["same_code"] is False
    (edited,) = out["changed_code"]
    assert edited["ppid"] == driver and edited["kernels"] == 0
    # a cluster started after the environment changed spawns workers that see it
    assert out["same_environment"] is False
    (changed,) = out["changed_env"]
    assert changed["ppid"] == driver and changed["probe"] == "changed"
    assert changed["kernels"] == 0 and changed["added"] == added  # the nanny's environment
    # string hashes (so set orders) agree between forked and spawned workers
    assert len({w["hash"] for w in [*forked, again, changed]}) == 1


def test_the_users_start_method_is_kept():
    import dask

    key = "distributed.worker.multiprocessing-method"
    assert user_unset(WORKER_START) == WORKER_START
    with dask.config.set({key: "fork"}):
        assert user_unset(WORKER_START) == {}


def test_console_script_exit_codes_and_output():
    """``console()`` leaves with ``os._exit``: the exit code, stdout and stderr must get
    out all the same."""
    ok = _python(["-m", "mcalflow.cli", "run", "--help"])
    assert ok.returncode == 0 and "usage: mcalflow run" in ok.stdout
    usage = _python(["-m", "mcalflow.cli", "no-such-command"])
    assert usage.returncode == 2 and "invalid choice" in usage.stderr
    refused = _python(["-m", "mcalflow.cli", "summarize", "/no/such/run", "--cut", "flags == 0"])
    assert refused.returncode == 2 and "mcalflow summarize: error:" in refused.stderr
    piped = subprocess.run(f"{sys.executable} -m mcalflow.cli --help | head -c 100000",
                           shell=True, capture_output=True, text=True, timeout=120)
    assert "usage: mcalflow" in piped.stdout  # flushed into a pipe before leaving


def test_parser_imports_no_heavy_module():
    """Every command builds the whole parser first; `mcalflow run` starts the workers'
    server right after it, so the parser must not import the pipeline's modules."""
    heavy = ("numba", "xarray", "distributed", "dask", "pandas", "numpy", "galsim",
             "matplotlib", "pyarrow", "mcalflow.measurement")
    code = ("import sys, mcalflow.cli as c; c.build_parser(); "
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))")
    proc = _python(["-c", code], env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


# `mcalflow run` as a script: the driver's modules at the end, and what the run says
RUN = textwrap.dedent("""
    import json, sys
    from mcalflow.cli import main

    if __name__ == "__main__":
        code = main(["run", sys.argv[1], "--out", sys.argv[2], "--workers", "1",
                     "--no-progress", "--batch-size", "4"])
        print("RUN", json.dumps({"code": code, "numba": "numba" in sys.modules}))
""")


def test_run_leaves_the_kernels_to_the_worker_server(tmp_path, noisy_meds):
    """With a LocalCluster, `mcalflow run` has the worker server load the kernels of its
    first input, so the driver imports neither numba nor the kernels (0.25 s)."""
    import pyarrow.parquet as pq

    script = tmp_path / "run.py"
    script.write_text(RUN)
    out = tmp_path / "out"
    proc = _python([str(script), noisy_meds(6), str(out)], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.split("RUN", 1)[1])
    assert seen == {"code": 0, "numba": False}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["objects"] == 6 and summary["warmup_seconds"] == 0.0
    rows = sum(pq.read_metadata(p).num_rows for p in (out / "catalog").glob("*.parquet"))
    assert rows == 6
