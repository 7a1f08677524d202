"""The engine's disk-cached tables: bit for bit, recomputed when damaged or unwritable."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mcalflow.metacal import tables


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MCALFLOW_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _maker(calls: list):
    def make():
        calls.append(1)
        return np.linspace(0.0, 1.0, 1001) ** 0.5

    return make


def test_table_is_computed_once_and_read_back_bit_for_bit(cache):
    calls = []
    first = tables.cached_table("t", _maker(calls))
    second = tables.cached_table("t", _maker(calls))
    assert len(calls) == 1
    assert first.tobytes() == second.tobytes() == _maker([])().tobytes()
    (name,) = os.listdir(cache)
    assert name == f"t-galsim{tables.galsim_version()}.npy"


def test_damaged_or_unwritable_cache_means_computing_again(cache, monkeypatch):
    calls = []
    tables.cached_table("t", _maker(calls))
    (path,) = cache.iterdir()
    path.write_bytes(path.read_bytes()[:50])  # truncated
    again = tables.cached_table("t", _maker(calls))
    assert len(calls) == 2 and again.tobytes() == _maker([])().tobytes()
    monkeypatch.setenv("MCALFLOW_CACHE_DIR", "/proc/no-such-dir")  # cannot be created
    assert tables.cached_table("t", _maker(calls)).tobytes() == again.tobytes()
    assert len(calls) == 3
