"""Cuts saved with a run: ``DIR/cuts.json``, written by the dashboard, read by ``summarize``.

The file is ``{"cuts": ["s2n > 15 & flags == 0", ...]}``: cut expressions in the order
they were saved, each checked with :func:`mcalflow.stats.cuts.check_cuts` when written
and when read (a hand-edited file with an unsafe or unknown expression is refused with
the cut's error, never evaluated). Written atomically.
"""

from __future__ import annotations

import json
import os

from mcalflow.errors import InputError
from mcalflow.io.catalog import write_bytes_atomic
from mcalflow.stats.cuts import check_cuts

CUTS_JSON = "cuts.json"


def saved_cuts_path(out: str) -> str:
    """Path of the saved cuts of run directory ``out``."""
    return os.path.join(out, CUTS_JSON)


def load_saved_cuts(out: str) -> list[str]:
    """The cuts saved in ``out`` (``[]`` when there is no ``cuts.json``).

    Raises
    ------
    ValueError
        When the file is not a list of cuts, or a cut is not valid
        (:class:`~mcalflow.stats.cuts.CutError`).
    """
    path = saved_cuts_path(out)
    if not os.path.exists(path):
        return []
    try:
        with open(path) as fh:
            data = json.load(fh)
    except ValueError as err:
        raise InputError(f"{path} is not valid JSON ({err})") from None
    cuts = data.get("cuts") if isinstance(data, dict) else None
    if not isinstance(cuts, list) or not all(isinstance(c, str) for c in cuts):
        raise InputError(f"{path}: expected {{\"cuts\": [\"expression\", ...]}}")
    if cuts:
        check_cuts(cuts)
    return cuts


def save_cuts(out: str, cuts: list[str]) -> str:
    """Write ``cuts`` (checked, duplicates dropped, order kept) to ``out/cuts.json``.

    Returns
    -------
    str
        The path written.
    """
    unique = list(dict.fromkeys(c.strip() for c in cuts))
    if unique:
        check_cuts(unique)
    text = json.dumps({"cuts": unique}, indent=2) + "\n"
    return write_bytes_atomic(saved_cuts_path(out), text.encode())
