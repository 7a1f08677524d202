"""Fixtures and markers shared by the test modules.

Helpers that are plain functions (fake batches, synthetic catalogs, brute-force
estimates, assertions) live in :mod:`mcalflow.testing`; this file only holds what
pytest itself provides: fixtures and the ``needs_shared_data`` marker.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import pytest

from mcalflow.sims.paths import shared_data_dir
from mcalflow.stamps import StampBatch


def _shared_data_present() -> bool:
    return (shared_data_dir() / "cosmos_fits").is_dir()


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "needs_shared_data: skip unless the shared simulation data (COSMOS "
                   "catalogs, GalSim real galaxies; MCALFLOW_SHARED_DATA) is present")


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("needs_shared_data") and not _shared_data_present():
        pytest.skip(f"shared simulation data not found at {shared_data_dir()} (set "
                    f"MCALFLOW_SHARED_DATA to the folder with cosmos_fits/ and galsim_real/)")


@pytest.fixture(scope="session")
def noisy_exponentials() -> Callable[..., StampBatch]:
    """``(n, seed=4) -> StampBatch``: the noisy exponentials the run tests measure.

    :func:`mcalflow.testing.exponential_batch` with shear (0.02, 0), pixel noise 5 (S/N
    ~ 10-50) and no ring; made once per ``(n, seed)`` and shared, so copy an array
    before changing it.
    """
    from mcalflow.testing import exponential_batch

    @functools.cache
    def make(n: int, seed: int = 4) -> StampBatch:
        return exponential_batch(n, (0.02, 0.0), noise=5.0, seed=seed, ring=False)

    return make


@pytest.fixture(scope="session")
def noisy_meds(tmp_path_factory, noisy_exponentials) -> Callable[..., str]:
    """``(n, seed=4) -> path``: a MEDS file of ``noisy_exponentials(n, seed)``.

    Written once per ``(n, seed)`` a session; read it, do not change it.
    """
    from mcalflow.io import write_meds

    root = tmp_path_factory.mktemp("noisy_meds")

    @functools.cache
    def path(n: int, seed: int = 4) -> str:
        out = str(root / f"exponentials-{n}-{seed}.fits")
        write_meds(out, noisy_exponentials(n, seed))
        return out

    return path
