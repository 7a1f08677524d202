"""Compile the numba kernels once, in the driver, before the workers need them.

The kernels are compiled with ``cache=True``: the first process that runs them writes
the machine code to numba's cache and every later process loads it. Without a warm-up
every worker of the first run after an install compiles the same kernels at the same
time, each on its own core, while the progress bar sits at 0%. Measuring two objects of
the run's own input in the driver compiles exactly the signatures the workers will use
(same dtypes, same optional arrays) once; the workers then load them.

Once warm, a run's warm-up only loads cached kernels it will not use (~1 s of the
driver's CPU while the workers start on the same cores). So each warm-up leaves a marker
in mcalflow's cache directory (:func:`mcalflow.metacal.tables.cache_dir`) named by a hash
of what it covered: the configuration, the dtypes and layout of the input's arrays, the
numba and Python versions and numba's own cache state for every mcalflow kernel (the
index file of each, with its modification time). A later warm-up with the same hash
skips; anything that could make a worker compile (a new kernel signature, an edited
``*_nb.py``, a removed cache) changes the hash.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numba
import numpy as np
from numba.core import event
from numba.core.registry import CPUDispatcher

from mcalflow.config import MetacalConfig
from mcalflow.io.inputs import open_input
from mcalflow.io.protocol import has_rows
from mcalflow.measurement import measure_batch
from mcalflow.metacal.engine_fourier import load_tables
from mcalflow.metacal.tables import cache_dir
from mcalflow.stamps import StampBatch

#: seconds of compiling before the warm-up says what it is doing (a short compile needs
#: no message; a warm cache compiles nothing and says nothing, however loaded the machine)
NOTICE_AFTER = 1.0


class _CompileListener(event.Listener):
    """Sets ``started`` when numba compiles anything (its ``numba:compile`` event fires
    after a cache miss only: loading a cached kernel is not compiling)."""

    def __init__(self) -> None:
        self.started = threading.Event()

    def on_start(self, ev: event.Event) -> None:
        self.started.set()

    def on_end(self, ev: event.Event) -> None:
        pass


def warm_kernels(path: str, config: MetacalConfig, start: int = 0, quiet: bool = False,
                 source=None, trust_marker: bool = True) -> float:
    """Measure two objects of input ``path`` in this process, compiling what is missing.

    Skipped when a marker says an earlier warm-up covered the same kernels and numba's
    cache is as it left it (module docstring).

    Parameters
    ----------
    path : str
        An input of the run (its objects have the layout the workers will see).
    config : MetacalConfig
        The run's configuration (engine, estimator, kernel select the kernels).
    start : int
        First object to use.
    quiet : bool
        Say nothing, even when compiling.
    source : StampSource, optional
        ``path`` already opened.
    trust_marker : bool
        Skip when the marker matches; False always measures (the kernels are then
        loaded in this process, e.g. before timing it).

    Returns
    -------
    float
        Seconds spent (0.0 when skipped).
    """
    if source is not None and has_rows(source):  # rows, not stamps: nothing to compile
        return 0.0
    source = source if source is not None else open_input(path)
    t0 = time.perf_counter()
    done = threading.Event()
    compiling = _CompileListener()

    def notice() -> None:
        if compiling.started.wait() and not done.wait(NOTICE_AFTER) and not quiet:
            print("mcalflow run: compiling numba kernels (first run after an install only; "
                  "later runs load them from the cache)...", file=sys.stderr, flush=True)

    thread = threading.Thread(target=notice, daemon=True)
    thread.start()
    try:
        with event.install_listener("numba:compile", compiling):
            # reading compiles too (the batch's pixel checks, mcalflow.stamps_nb)
            batch = source.read_batch(start, min(len(source), start + 2))
            if trust_marker and _is_marked(config, batch):
                return 0.0
            load_tables()  # imports GalSim (no compiling): only when measuring
            measure_batch(batch, config)
    finally:
        compiled = compiling.started.is_set()
        done.set()
        compiling.started.set()  # wake the notice, which then sees done
        thread.join()
    elapsed = time.perf_counter() - t0
    if elapsed > NOTICE_AFTER and compiled and not quiet:
        print(f"mcalflow run: kernels compiled in {elapsed:.0f} s", file=sys.stderr, flush=True)
    _mark(config, batch)
    return elapsed


def typical_batch() -> StampBatch:
    """Two noisy round Gaussians with the arrays a MEDS reader gives (weights, a bit
    mask, noise cutouts; 48x48 stamps, a 25x25 PSF), without GalSim."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[:48, :48] - 23.5
    image = np.exp(-(x * x + y * y) / 8.0) + rng.normal(0.0, 0.01, (2, 48, 48))
    py, px = np.mgrid[:25, :25] - 12.0
    psf = np.exp(-(px * px + py * py) / 4.5)
    return StampBatch.from_arrays(image, np.full(image.shape, 1e4), psf / psf.sum(),
                                  bmask=np.zeros(image.shape, np.int32),
                                  noise=rng.normal(0.0, 0.01, image.shape))


def warm_typical_kernels(config: MetacalConfig | None = None) -> bool:
    """Load (or compile) the kernels of :func:`typical_batch` with ``config`` in this
    process, for the server LocalCluster workers fork from: best effort, since a worker
    without them loads what it needs in its first task.

    Parameters
    ----------
    config : MetacalConfig, optional
        Default: the default configuration.

    Returns
    -------
    bool
        Whether the measurement ran.
    """
    try:
        measure_batch(typical_batch(), config or MetacalConfig())
    except Exception:  # noqa: BLE001 - the workers then warm themselves, as before
        return False
    return True


def warm_server_kernels(run: dict | None = None) -> None:
    """In the worker server (:mod:`mcalflow.pipeline.preload`): :func:`warm_kernels` on
    the first input of ``run``, as the driver would (the same notice when compiling,
    the same marker), or :func:`warm_typical_kernels` without a run or when its input
    cannot be read (the driver then says what is wrong with it).

    Parameters
    ----------
    run : dict, optional
        ``inputs`` (list of str), ``paired`` (bool), ``config`` (a run.yaml or None),
        ``overrides`` (:func:`~mcalflow.pipeline.spec.load_config`'s) as
        ``mcalflow run`` got them, and ``quiet`` (no notice when compiling).
    """
    if run is not None:
        try:
            from mcalflow.pipeline.plan import resolve_inputs
            from mcalflow.pipeline.spec import RunSpec, load_config

            config, _ = load_config(run.get("config"), run.get("overrides") or {})
            spec = RunSpec(inputs=list(run["inputs"]), out=os.getcwd(), config=config,
                           paired=bool(run.get("paired")))
            # measured even when the marker says the cache is warm: the point is to
            # have the kernels in this process's memory, for its forks
            warm_kernels(resolve_inputs(spec)[0][0], config, quiet=bool(run.get("quiet")),
                         trust_marker=False)
            return
        except Exception:  # noqa: BLE001 - the driver reports a bad run; warm as usual
            pass
    warm_typical_kernels()


def warm_key(config: MetacalConfig, batch) -> str:
    """Hash of what a warm-up of ``batch`` with ``config`` covers (module docstring)."""
    arrays = {name: None if a is None else [a.dtype.str, a.ndim, bool(a.flags.c_contiguous)]
              for name, a in vars(batch).items()
              if a is None or isinstance(a, np.ndarray)}
    record = {"config": config.to_dict(), "arrays": arrays, "numba": numba.__version__,
              "python": sys.version, "machine": platform.machine(),
              "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR"), "kernels": _kernel_index()}
    text = json.dumps(record, sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def _kernel_index() -> list:
    """Numba's cache index of every mcalflow kernel: path, mtime and size (or None)."""
    seen, out = set(), []
    for name, module in list(sys.modules.items()):
        if not name.startswith("mcalflow"):
            continue
        for f in list(vars(module).values()):
            if isinstance(f, CPUDispatcher) and id(f) not in seen:
                seen.add(id(f))
                index = getattr(getattr(getattr(f, "_cache", None), "_cache_file", None),
                                "_index_path", None)  # numba's cache internals, 0.58-0.61
                if index is None:
                    out.append([name, f.__name__, None])
                    continue
                try:
                    st = os.stat(index)
                    out.append([index, st.st_mtime_ns, st.st_size])
                except OSError:
                    out.append([index, None])
    return sorted(out, key=str)


def _marker(config: MetacalConfig, batch) -> Path:
    return cache_dir() / "warm" / warm_key(config, batch)


def _is_marked(config: MetacalConfig, batch) -> bool:
    try:
        return _marker(config, batch).exists()
    except Exception:  # noqa: BLE001 - no marker only means warming up as before
        return False


def _mark(config: MetacalConfig, batch) -> None:
    """Leave the marker (best effort: an unwritable cache only means warming up again)."""
    try:
        marker = _marker(config, batch)
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.touch()
    except Exception:  # noqa: BLE001
        pass


def measure_rate(path: str, config: MetacalConfig, start: int = 0, n: int = 200,
                 source=None) -> float:
    """Objects per second per core: ``n`` objects of input ``path`` measured here, warm.

    Used by ``mcalflow run --dry-run`` to estimate the run time; the kernels are warmed
    first so compilation is not counted.
    """
    source = source if source is not None else open_input(path)
    warm_kernels(path, config, start, source=source, trust_marker=False)
    batch = source.read_batch(start, min(len(source), start + n))
    t0 = time.perf_counter()
    measure_batch(batch, config)
    return len(batch) / (time.perf_counter() - t0)
