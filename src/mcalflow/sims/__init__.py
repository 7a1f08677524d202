"""The paper's image simulations (BDK, BDK+stars, RG), the toy model and designs.

``run_sim(SimConfig(...), out)`` writes one MEDS file per design member, a truth
table and ``sim.json``; ``toy_catalog`` builds toy-model catalogs directly.
"""

from mcalflow.sims.config import SimConfig
from mcalflow.sims.design import Member, SimDescription, design_members

__all__ = ["SimConfig", "Member", "SimDescription", "design_members", "run_sim", "toy_catalog"]


def __getattr__(name):  # lazy: the runner pulls in dask and the io package
    if name == "run_sim":
        from mcalflow.sims.runner import run_sim

        return run_sim
    if name == "toy_catalog":
        from mcalflow.sims.toy import toy_catalog

        return toy_catalog
    raise AttributeError(name)
