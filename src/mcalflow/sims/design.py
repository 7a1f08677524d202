"""Noise-cancelling designs: the members of a simulation and its ``sim.json``.

A design is the list of members drawn for every galaxy. All members of a galaxy
share its parameters, offset, noise and fixnoise field (and mask); they differ only
in the sign of the shear, the sign of both noise fields and a 90-degree rotation of
the intrinsic scene (galaxy and offset). ``sim.json`` lists them so the pipeline can
pair halves.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

SIM_JSON_VERSION = 1


@dataclass(frozen=True)
class Member:
    """One member of a design.

    Attributes
    ----------
    name : str
        File stem (``plus``, ``minus_rot_neg``, ``sim``...).
    sign : int
        +1 or -1: the shear applied is ``sign * g``.
    negate_noise : bool
        Image noise and fixnoise field are both negated.
    rotate : bool
        Intrinsic galaxy and its offset rotated by 90 degrees before shearing.
    """

    name: str
    sign: int = 1
    negate_noise: bool = False
    rotate: bool = False

    @property
    def is_reference(self) -> bool:
        """The member whose measurement decides the preselection (``plus`` / ``sim``)."""
        return self.sign == 1 and not self.negate_noise and not self.rotate


def design_members(paired: bool, negate_noise: bool = False, rotate: bool = False) -> list[Member]:
    """Members of a design; unpaired runs have the single member ``sim``."""
    if not paired:
        if negate_noise or rotate:
            raise ValueError("--negate-noise and --rotate need --paired")
        return [Member("sim")]
    members = []
    for rot in ([False, True] if rotate else [False]):
        for neg in ([False, True] if negate_noise else [False]):
            for sign, label in ((1, "plus"), (-1, "minus")):
                name = label + ("_rot" if rot else "") + ("_neg" if neg else "")
                members.append(Member(name, sign, neg, rot))
    return members


@dataclass
class SimDescription:
    """Content of ``sim.json``: enough to pair members and to regenerate the run."""

    kind: str
    n: int
    seed: int
    shear: list[float] | None
    noise_sigma: float
    members: list[Member]
    options: dict = field(default_factory=dict)
    n_written: int | None = None
    files: dict = field(default_factory=dict)
    version: int = SIM_JSON_VERSION

    def to_dict(self) -> dict:
        d = asdict(self)
        d["members"] = [
            {"name": m.name, "file": self.files.get(m.name, f"{m.name}.fits"), "sign": m.sign,
             "negate_noise": m.negate_noise, "rotate": m.rotate}
            for m in self.members
        ]
        d.pop("files")
        return d

    def write(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def read(cls, path: str | Path) -> SimDescription:
        d = json.loads(Path(path).read_text())
        members = [Member(m["name"], m["sign"], m["negate_noise"], m["rotate"])
                   for m in d["members"]]
        files = {m["name"]: m["file"] for m in d["members"]}
        return cls(kind=d["kind"], n=d["n"], seed=d["seed"], shear=d["shear"],
                   noise_sigma=d["noise_sigma"], members=members, options=d["options"],
                   n_written=d.get("n_written"), files=files, version=d.get("version", 1))
