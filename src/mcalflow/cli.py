"""`mcalflow` command line: a thin layer over the public API.

Each sub-command lives beside the code it drives and registers itself here through a
``register(subparsers)`` function, so this file only lists them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
    """Entry point of the ``mcalflow`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
