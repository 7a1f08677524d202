"""Simulations streamed into a run: each part renders its own objects where it is measured.

A :class:`SimulatedStamps` is one member of a design (``plus``, ``minus_neg``, ...)
behind the :class:`~mcalflow.io.StampSource` protocol: ``read_batch(start, stop)``
renders objects ``start..stop`` with :func:`~mcalflow.sims.render.render_range`, the
function the MEDS writer uses, and stacks them with
:func:`~mcalflow.sims.runner.member_batch`, so object ``k`` is the object ``k`` that
``mcalflow sim`` writes, bit for bit (the file may round it to float32). Nothing is
written; the source holds only its :class:`~mcalflow.sims.config.SimConfig` and member,
so it pickles to any worker.

Members differing only in the sign of the noise (``plus`` / ``plus_neg``) have the same
noiseless image. A process keeps the noiseless images of its last few ranges
(:data:`MODEL_CACHE_RANGES`), so when the parts of one range of every member are measured
in one task (:func:`mcalflow.pipeline.graph.design_tasks`), each galaxy is rendered
once per shear sign and rotation. The cache holds outputs of the same rendering
function, so a hit is exact.

:class:`ToyCatalog` is the toy model (section 9) behind the same protocol plus
``read_table``: its "measurements" are analytic, so its parts are rows, not pixels.

The fingerprint of a source (:meth:`SimulatedStamps.fingerprint`) hashes its full
description (kind, n, seed, shear, every option, member, :data:`RENDER_VERSION` and the
GalSim and NumPy versions), so a resumed run refuses a changed simulation.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa

from mcalflow.io.protocol import check_range
from mcalflow.sims.config import SimConfig
from mcalflow.sims.design import Member, design_members
from mcalflow.sims.toy import ToyConfig, toy_catalog
from mcalflow.stamps import StampBatch

#: version of what the renderer draws for a given description; bump it with any change
#: to the sims that changes a pixel, a noise draw or a truth value (a resumed streamed
#: run then refuses its old parts instead of mixing two simulations)
RENDER_VERSION = 2  # 2: BDK drawn by the k-space renderer (mcalflow.sims.kdraw)
#: ranges whose noiseless images a process keeps: a task renders one range of every
#: member, so two cover a task and its successor (at 500 objects a range, ~10 MB each
#: per shear sign and rotation)
MODEL_CACHE_RANGES = 2

_cache: OrderedDict[tuple, dict] = OrderedDict()
_cache_lock = threading.Lock()


def _versions() -> dict:
    import galsim  # here, not at the top: the toy model's sources need no GalSim

    return {"render_version": RENDER_VERSION, "galsim": galsim.__version__,
            "numpy": np.__version__}


def _digest(description: dict) -> str:
    record = json.dumps(description, sort_keys=True, default=str)
    return hashlib.blake2b(record.encode(), digest_size=16).hexdigest()


def _half(member: Member) -> str:
    return "plus" if member.sign > 0 else "minus"


class SimulatedStamps:
    """One member of a BDK or RG design, rendered on demand.

    Parameters
    ----------
    cfg : SimConfig
        The simulation (``paired`` for a design with halves); no ``preselect``.
    member : Member
        Which member of ``cfg.members`` this source renders.

    Attributes
    ----------
    half : str or None
        ``"plus"`` / ``"minus"`` in a paired design (what the planner pairs by).
    shear : tuple or None
        The design's true shear of the plus half.
    """

    def __init__(self, cfg: SimConfig, member: Member):
        if cfg.preselect is not None:
            raise ValueError("streamed simulations have no preselection (every object has "
                             "its row); select with a cut on s2n instead")
        if member not in cfg.members:
            raise ValueError(f"member {member.name!r} is not in the design "
                             f"{[m.name for m in cfg.members]}")
        self.cfg = cfg
        self.member = member
        self.half = _half(member) if cfg.paired else None
        self.shear = cfg.shear

    @property
    def name(self) -> str:
        return self.member.name

    def __len__(self) -> int:
        return self.cfg.n

    def __repr__(self) -> str:
        return f"SimulatedStamps({self.cfg.kind!r}, {self.member.name!r}, n={self.cfg.n})"

    @property
    def has_patch(self) -> bool:
        """Always: ``patch = id // patch_size``, shared by the members of a galaxy."""
        return True

    def positions(self, rows=None) -> tuple:
        """No sky positions: ``(None, None, True)``."""
        return None, None, True

    def description(self) -> dict:
        """Everything that decides the rendered pixels (plus the renderer's version)."""
        return {"source": "mcalflow.sims.stream", **self.cfg.to_dict(),
                "member": asdict(self.member), **_versions()}

    def fingerprint(self) -> dict:
        """``size`` = objects, ``hash`` of :meth:`description`, and the description."""
        desc = self.description()
        return {"size": self.cfg.n, "mtime_ns": 0, "hash": _digest(desc), "description": desc}

    def read_batch(self, start: int, stop: int) -> StampBatch:
        """Objects ``start <= i < stop`` rendered now (as ``mcalflow sim`` writes them)."""
        # here, not at the top: the renderer imports GalSim and its numba kernels, which
        # the toy model's sources (ToyCatalog, below) do not need
        from mcalflow.sims.render import render_range
        from mcalflow.sims.runner import member_batch

        start, stop = check_range(start, stop, self.cfg.n, self.name)
        key = (self.cfg, start, stop)
        with _cache_lock:
            models = _cache.get(key)
            if models is None:
                models = _cache[key] = {}
                while len(_cache) > MODEL_CACHE_RANGES:
                    _cache.popitem(last=False)
            else:
                _cache.move_to_end(key)
        _, out = render_range(self.cfg, start, stop, members=[self.member], models=models)
        return member_batch(self.cfg, out[self.member.name], np.arange(start, stop))


def clear_model_cache() -> None:
    """Forget the noiseless images this process kept (tests, benchmarks)."""
    with _cache_lock:
        _cache.clear()


@dataclass(frozen=True)
class ToyDesign:
    """A toy-model design (paper section 9): ``n`` objects, true shear, optional rotation.

    Parameters
    ----------
    n, seed : int
    shear : (float, float)
    rotate : bool
        Add the 90-degree rotated pairs.
    toy : ToyConfig
    """

    n: int
    seed: int
    shear: tuple[float, float]
    rotate: bool = False
    toy: ToyConfig = ToyConfig()

    @property
    def members(self) -> list[Member]:
        return design_members(True, False, self.rotate)


class ToyCatalog:
    """One member of a toy design: analytic catalog rows, no pixels.

    Follows the :class:`~mcalflow.io.StampSource` protocol for planning (``name``,
    ``__len__``, ``has_patch``, ``positions``, ``fingerprint``) and gives its parts'
    rows with :meth:`read_table` (the pipeline measures nothing for it).
    """

    def __init__(self, design: ToyDesign, member: Member):
        if member not in design.members:
            raise ValueError(f"member {member.name!r} is not in the toy design")
        self.design = design
        self.member = member
        self.half = _half(member)
        self.shear = design.shear

    @property
    def name(self) -> str:
        return self.member.name

    def __len__(self) -> int:
        return self.design.n

    def __repr__(self) -> str:
        return f"ToyCatalog({self.member.name!r}, n={self.design.n})"

    @property
    def has_patch(self) -> bool:
        """Always: ``patch = id``."""
        return True

    def positions(self, rows=None) -> tuple:
        return None, None, True

    def description(self) -> dict:
        d = self.design
        return {"source": "mcalflow.sims.stream.toy", "kind": "toy", "n": d.n, "seed": d.seed,
                "shear": list(d.shear), "rotate": d.rotate, "toy": asdict(d.toy),
                "member": asdict(self.member), "render_version": RENDER_VERSION,
                "numpy": np.__version__}

    def fingerprint(self) -> dict:
        desc = self.description()
        return {"size": self.design.n, "mtime_ns": 0, "hash": _digest(desc),
                "description": desc}

    def read_table(self, start: int, stop: int) -> pa.Table:
        """Catalog rows of objects ``start <= i < stop`` (the ``mcalflow.schema`` columns)."""
        start, stop = check_range(start, stop, self.design.n, self.name)
        d, m = self.design, self.member
        g = (m.sign * d.shear[0], m.sign * d.shear[1])
        return toy_catalog(d.seed, stop - start, g, d.toy, rotate=m.rotate, start=start)

    def read_batch(self, start: int, stop: int) -> StampBatch:
        raise TypeError("the toy model has no pixels; its rows come from read_table")


def design_sources(design: SimConfig | ToyDesign) -> list[SimulatedStamps | ToyCatalog]:
    """One streamed source per member of a design, in the design's member order."""
    if isinstance(design, ToyDesign):
        return [ToyCatalog(design, m) for m in design.members]
    return [SimulatedStamps(design, m) for m in design.members]


__all__ = ["RENDER_VERSION", "SimulatedStamps", "ToyCatalog", "ToyDesign",
           "clear_model_cache", "design_sources"]
