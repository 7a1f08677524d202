"""`mcalflow` command line: a thin layer over the public API.

Each sub-command lives beside the code it drives and registers itself here through a
``register(subparsers)`` function, so this file only lists them.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import sys
import threading
from typing import NoReturn

#: module providing ``register(subparsers)`` for each group of sub-commands
COMMAND_MODULES = (
    "mcalflow.demo",
    "mcalflow.sims.cli",
    "mcalflow.pipeline.cli",
    "mcalflow.pipeline.validate",
    "mcalflow.dashboard.cli",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered sub-command."""
    parser = argparse.ArgumentParser(
        prog="mcalflow", description="Metacalibration shear measurement at catalog scale."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:  # a sub-command group not built yet
            if err.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one ``mcalflow`` command; returns its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    result = args.func(args)
    return int(result or 0)


def console() -> NoReturn:
    """Entry point of the ``mcalflow`` console script: :func:`main`, then a quick exit.

    After a command everything is written and closed, but the interpreter's teardown
    still frees every object of every module one by one (numba, pandas, xarray, Dask):
    0.4-0.65 s after a run. So, once the other threads are done and the ``atexit``
    handlers have run (they flush logs and stop child processes), the process leaves
    without it.
    """
    try:
        code = main()
    except SystemExit as err:  # argparse's --help and usage errors; sys.exit("message")
        code = err.code or 0
        if not isinstance(code, int):
            print(code, file=sys.stderr)
            code = 1
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    console()
