"""Where the shared simulation inputs (COSMOS fits, real-galaxy catalogs) live.

The files are not part of the repository: they are read from ``$MCALFLOW_SHARED_DATA``
or, by default, ``../shared/data`` next to the repository root.
"""

from __future__ import annotations

import os
from pathlib import Path

from mcalflow.errors import SharedDataMissing

ENV_VAR = "MCALFLOW_SHARED_DATA"


def shared_data_dir() -> Path:
    """The shared data folder (may not exist)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env)
    return (Path(__file__).parents[3] / ".." / "shared" / "data").resolve()


def shared_file(*parts: str) -> Path:
    """Path of a shared data file, raising :class:`SharedDataMissing` if absent."""
    path = shared_data_dir().joinpath(*parts)
    if not path.exists():
        raise SharedDataMissing(
            f"shared data file {path} not found; set ${ENV_VAR} to the folder holding "
            "cosmos_fits/ and galsim_real/ (see ../shared/data/README.md)"
        )
    return path
