"""What a run is: its specification (``RunSpec``, ``run.yaml``) and its record ``run.json``.

``run.json`` records the inputs with their sizes and fingerprints, the configuration,
the cuts and the batch size (the parts and their tokens follow from those), so a resumed
run can refuse anything that would mix two catalogs and ``summarize`` can re-cut the
catalog without re-measuring. It grows with the inputs, never with the objects.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import yaml

from mcalflow.config import MetacalConfig
from mcalflow.errors import InputError, InputNotFoundError, RunError
from mcalflow.io.catalog import write_bytes_atomic
from mcalflow.io.fingerprint import describe_change
from mcalflow.numerics import NUMERICS_VERSION
from mcalflow.pipeline.graph import InputPlan, Layout, config_key
from mcalflow.stats.cuts import check_cuts
from mcalflow.stats.sums import DEFAULT_CUTS

RUN_JSON = "run.json"
#: keys of run.yaml that are not MetacalConfig fields
RUN_KEYS = ("cuts", "npatch", "batch_size")
#: default objects per part: each part costs ~11 ms of a worker beyond measuring (open,
#: sums and report, the Parquet write and its fsyncs) and the engine's last chunk of a
#: part is partly empty, so 100 objects per part cost 14% more CPU per object than 500
#: (0.15 against 0.06 ms per object outside measuring); 500 is ~0.5 s of one core,
#: still a small unit to redo on a resume
BATCH_SIZE = 500
#: how to start afresh, in every refusal
AFRESH = "start afresh with --overwrite (replaces the run in it) or use a new --out directory"


@dataclass
class RunSpec:
    """Everything a run needs besides the cluster.

    Attributes
    ----------
    inputs : list of str or of StampSource
        Paths or glob patterns, or one simulation directory (with ``sim.json``), or
        opened readers (:class:`mcalflow.io.StampSource`, e.g. in-memory batches).
    out : str
        Output directory.
    config : MetacalConfig
    cuts : tuple of str
    npatch : int
        Jackknife patches (``patch`` column modulo npatch).
    batch_size : int
        Objects per part (one Parquet file, the unit of resuming). Default
        :data:`BATCH_SIZE`.
    paired : bool
        Read ``sim.json`` and keep the +g / -g halves apart.
    shear : (float, float) or None
        True shear of the plus half (default: from ``sim.json``).
    overwrite : bool
        Remove a previous run's outputs in ``out`` and start afresh.
    """

    inputs: list[str]
    out: str
    config: MetacalConfig = field(default_factory=MetacalConfig)
    cuts: tuple[str, ...] = DEFAULT_CUTS
    npatch: int = 100
    batch_size: int = BATCH_SIZE
    paired: bool = False
    shear: tuple[float, float] | None = None
    overwrite: bool = False

    def __post_init__(self):
        check_cuts(list(self.cuts))  # a bad cut fails here, before any work
        if self.npatch < 2:
            raise RunError(f"npatch must be >= 2 for jackknife errors (got {self.npatch})")
        if self.batch_size < 1:
            raise RunError(f"batch_size must be >= 1 (got {self.batch_size})")


def load_config(path: str | None, overrides: dict) -> tuple[MetacalConfig, dict]:
    """MetacalConfig and run options from a YAML file plus command-line overrides.

    Parameters
    ----------
    path : str or None
        ``run.yaml`` with any of: engine, kernel, estimator, step, fixnoise, seed,
        types, symmetrize_mask, max_mfrac, wmom_fwhm, cuts (list), npatch, batch_size.
    overrides : dict
        Values given on the command line (None entries are ignored).

    Returns
    -------
    MetacalConfig, dict
    """
    data = {}
    if path:
        if not os.path.isfile(path):
            raise InputNotFoundError(f"run configuration not found: {path}")
        with open(path) as fh:
            try:
                data = yaml.safe_load(fh) or {}
            except yaml.YAMLError as err:
                text = " ".join(str(err).split())
                raise InputError(f"{path} is not valid YAML: {text}") from None
        if not isinstance(data, dict):
            raise RunError(f"{path}: expected a mapping of options")
    data.update({k: v for k, v in overrides.items() if v is not None})
    run = {"cuts": list(DEFAULT_CUTS), "npatch": 100, "batch_size": BATCH_SIZE}
    for key in RUN_KEYS:
        if key in data:
            run[key] = data.pop(key)
    if isinstance(run["cuts"], str):
        run["cuts"] = [run["cuts"]]
    return MetacalConfig.from_dict(data), run


def load_run(out: str) -> dict:
    """The ``run.json`` of a finished or interrupted run."""
    path = os.path.join(out, RUN_JSON)
    if not os.path.exists(path):
        raise InputNotFoundError(f"{path} not found: is {out} an mcalflow run directory?")
    with open(path) as fh:
        return json.load(fh)


def run_inputs(run: dict) -> list[InputPlan]:
    """The inputs recorded in a run's ``run.json`` (sizes, fingerprints, halves)."""
    halves = run.get("halves")
    return [InputPlan(path, run["sizes"][path], run["fingerprints"][path],
                      halves[path] if halves else None) for path in run["inputs"]]


def run_layout(out: str, run: dict) -> Layout:
    """The part layout of a recorded run."""
    config = MetacalConfig.from_dict(run["config"])
    # the recorded version: a run measured by an older mcalflow still summarizes
    return Layout(os.path.join(out, "catalog"), run["batch_size"],
                  config_key(config, run.get("numerics")))


def write_run_json(spec: RunSpec, plan) -> None:
    """Record the run (``plan``: a :class:`mcalflow.pipeline.plan.RunPlan`).

    O(inputs): the parts follow from the sizes and the batch size.
    """
    run = {
        "inputs": plan.paths, "halves": plan.halves,
        "shear": list(plan.shear) if plan.shear else None,
        "sizes": {inp.path: inp.n for inp in plan.inputs},
        "fingerprints": {inp.path: inp.fingerprint for inp in plan.inputs},
        "config": spec.config.to_dict(), "numerics": NUMERICS_VERSION,
        "cuts": list(spec.cuts), "npatch": spec.npatch,
        "batch_size": spec.batch_size, "patches": plan.patches,
        "parts": plan.n_parts, "objects": plan.n_objects,
    }
    write_bytes_atomic(os.path.join(spec.out, RUN_JSON), json.dumps(run, indent=2).encode())


def check_same_run(spec: RunSpec, inputs, fingerprints: dict[str, dict]) -> None:
    """Resuming with another configuration or a changed input would mix catalogs: refuse."""
    path = os.path.join(spec.out, RUN_JSON)
    if not os.path.exists(path):
        return
    try:
        old = load_run(spec.out)
    except ValueError as err:
        raise RunError(f"{path} is not readable ({err}); {AFRESH}") from None
    new = {"inputs": inputs, "config": spec.config.to_dict(), "batch_size": spec.batch_size,
           "cuts": list(spec.cuts), "npatch": spec.npatch}
    for key, value in new.items():
        if old.get(key) != value:
            # a single-number option can simply be given again (e.g. a run begun before
            # the default batch size changed)
            again = (f"to resume it, pass --{key.replace('_', '-')} {old[key]}; or "
                     if key in ("batch_size", "npatch") and isinstance(old.get(key), int)
                     else "")
            raise RunError(f"{spec.out} holds a run with a different {key} "
                             f"({old.get(key)!r} != {value!r}); {again}{AFRESH}")
    if old.get("numerics") != NUMERICS_VERSION:
        was = ("an mcalflow from before numerics versions" if old.get("numerics") is None
               else f"numerics version {old['numerics']}")
        raise RunError(f"{spec.out} holds parts measured by {was}; this mcalflow measures "
                       f"version {NUMERICS_VERSION}, whose numbers differ, so resuming would "
                       f"mix the two (`mcalflow summarize` still reads the run as it is); "
                       f"{AFRESH}")
    old_fps = old.get("fingerprints") or {}
    for path_in in inputs:
        before = old_fps.get(path_in)
        if before != fingerprints[path_in]:
            what = ("no fingerprint was recorded" if before is None
                    else describe_change(before, fingerprints[path_in]))
            raise RunError(f"input {path_in} changed since the run in {spec.out} began "
                             f"({what}); its finished parts would mix two versions of the "
                             f"input: {AFRESH}")
