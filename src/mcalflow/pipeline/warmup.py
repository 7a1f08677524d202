"""Compile the numba kernels once, in the driver, before the workers need them.

The kernels are compiled with ``cache=True``: the first process that runs them writes
the machine code to numba's cache and every later process loads it. Without a warm-up
every worker of the first run after an install compiles the same kernels at the same
time, each on its own core, while the progress bar sits at 0%. Measuring two objects of
the run's own input in the driver compiles exactly the signatures the workers will use
(same dtypes, same optional arrays) once; the workers then load them.
"""

from __future__ import annotations

import sys
import threading
import time

from numba.core import event

from mcalflow.config import MetacalConfig
from mcalflow.io.inputs import open_input
from mcalflow.io.protocol import has_rows
from mcalflow.measurement import measure_batch
from mcalflow.metacal.engine_fourier import load_tables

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
                 source=None) -> float:
    """Measure two objects of input ``path`` in this process, compiling what is missing.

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

    Returns
    -------
    float
        Seconds spent.
    """
    if source is not None and has_rows(source):  # rows, not stamps: nothing to compile
        return 0.0
    load_tables()  # imports GalSim: not compiling, so not inside the timed notice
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
            source = source if source is not None else open_input(path)
            measure_batch(source.read_batch(start, min(len(source), start + 2)), config)
    finally:
        compiled = compiling.started.is_set()
        done.set()
        compiling.started.set()  # wake the notice, which then sees done
        thread.join()
    elapsed = time.perf_counter() - t0
    if elapsed > NOTICE_AFTER and compiled and not quiet:
        print(f"mcalflow run: kernels compiled in {elapsed:.0f} s", file=sys.stderr, flush=True)
    return elapsed


def measure_rate(path: str, config: MetacalConfig, start: int = 0, n: int = 200,
                 source=None) -> float:
    """Objects per second per core: ``n`` objects of input ``path`` measured here, warm.

    Used by ``mcalflow run --dry-run`` to estimate the run time; the kernels are warmed
    first so compilation is not counted.
    """
    source = source if source is not None else open_input(path)
    warm_kernels(path, config, start, source=source)
    batch = source.read_batch(start, min(len(source), start + n))
    t0 = time.perf_counter()
    measure_batch(batch, config)
    return len(batch) / (time.perf_counter() - t0)
