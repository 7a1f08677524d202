"""The first run compiles the numba kernels once, in the driver; workers load them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap

# a "worker": measure the run's input and report every numba dispatcher that compiled
# instead of loading from the cache
WORKER = textwrap.dedent("""
    import sys, numba
    from mcalflow import MetacalConfig, measure_batch
    from mcalflow.io import open_input
    src = open_input(sys.argv[1])
    measure_batch(src.read_batch(0, len(src)), MetacalConfig())
    misses = sorted(
        f"{mod}.{name}" for mod, m in list(sys.modules.items()) if mod.startswith("mcalflow")
        for name, f in vars(m).items()
        if isinstance(f, numba.core.registry.CPUDispatcher) and f.stats.cache_misses)
    print("MISSES", misses)
""")
DRIVER = textwrap.dedent("""
    import sys
    from mcalflow.config import MetacalConfig
    from mcalflow.pipeline.warmup import warm_kernels
    print("SECONDS", warm_kernels(sys.argv[1], MetacalConfig()))
""")


def _python(script, path, cache_dir):
    # mcalflow's cache (the warm-up markers) beside numba's, both fresh for the test
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir),
           "MCALFLOW_CACHE_DIR": str(cache_dir) + "-mcalflow"}
    proc = subprocess.run([sys.executable, "-c", script, path], capture_output=True, text=True,
                          env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_driver_compiles_once_and_workers_load_the_cache(tmp_path, noisy_meds):
    path = noisy_meds(6)
    cache = tmp_path / "numba-cache"  # empty: as after an install
    first = _python(DRIVER, path, cache)
    assert "compiling numba kernels" in first.stderr  # the user is told what happens
    worker = _python(WORKER, path, cache)
    assert "MISSES []" in worker.stdout, worker.stdout
    again = _python(DRIVER, path, cache)
    assert "compiling" not in again.stderr  # a warm cache says nothing
    assert float(again.stdout.split()[-1]) == 0.0  # and the marker skips the warm-up
    shutil.rmtree(cache)  # numba's cache removed: the marker no longer matches
    third = _python(DRIVER, path, cache)
    assert "compiling numba kernels" in third.stderr
    assert "MISSES []" in _python(WORKER, path, cache).stdout
