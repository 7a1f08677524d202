"""Write a toy-model run: one catalog per member, ``truth.parquet`` and ``sim.json``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from mcalflow.sims.design import SimDescription, design_members
from mcalflow.sims.toy import ToyConfig, toy_catalog, toy_draws


def run_toy(out: str | Path, n: int, shear: tuple[float, float], seed: int = 0,
            paired: bool = False, rotate: bool = False,
            cfg: ToyConfig | None = None) -> SimDescription:
    """Write the toy model's catalogs (``<member>.parquet``) into ``out``."""
    cfg = ToyConfig() if cfg is None else cfg
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    members = design_members(paired, False, rotate)
    files = {}
    for m in members:
        g = (m.sign * shear[0], m.sign * shear[1])
        files[m.name] = f"{m.name}.parquet"
        pq.write_table(toy_catalog(seed, n, g, cfg, rotate=m.rotate), out / files[m.name])
    e, _ = toy_draws(seed, 0, n, cfg)
    pd.DataFrame({"id": np.arange(n), "group": np.arange(n), "e1": e.real, "e2": e.imag,
                  "g1": shear[0], "g2": shear[1]}).to_parquet(out / "truth.parquet", index=False)
    desc = SimDescription(kind="toy", n=n, seed=seed, shear=list(shear),
                          noise_sigma=cfg.noise, members=members,
                          options={"toy": vars(cfg) | {}, "paired": paired, "rotate": rotate},
                          n_written=n, files=files)
    desc.write(out / "sim.json")
    return desc
