"""Reductions: Dask Bag, Parquet batches, bounded memory at 1e6 (1e7 with -m slow) rows."""

import tracemalloc

import dask.bag as db
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mcalflow.stats.dask import aggregate, chunked, perpartition, reduce_parquet, reduction
from mcalflow.stats.sums import ShearSums, required_columns
from mcalflow.stats.synthetic import synthetic_catalog

CUTS = ["all", "s2n > 10 & T_ratio > 0.5 & flags == 0", "s2n > 20"]


def assert_same(a: ShearSums, b: ShearSums, rtol=1e-12):
    np.testing.assert_array_equal(a.patches, b.patches)
    np.testing.assert_array_equal(a.dataset["nobj"].values, b.dataset["nobj"].values)
    for v in a.dataset.data_vars:
        x, y = a.dataset[v].values, b.dataset[v].values
        np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * np.abs(y).max(), err_msg=v)


@pytest.fixture(scope="module")
def cat():
    out = synthetic_catalog(50_000, seed=7, npatch=16, nan_fraction=0.02)
    out["w"] = np.random.default_rng(1).uniform(0.5, 1.5, len(out["id"]))
    return out


def test_bag_reduction(cat):
    whole = ShearSums.from_table(cat, CUTS, patch="patch", weight="w")
    bag = db.from_sequence([pa.table(c) for c in chunked(cat, 3000)], npartitions=6)
    per, agg = reduction(CUTS, patch="patch", weight="w")
    for scheduler in ("sync", "threads"):
        got = bag.reduction(per, agg, split_every=2).compute(scheduler=scheduler)
        assert_same(got, whole)
    assert_same(agg([per([]), per(cat)]), whole)


def test_reduce_parquet(cat, tmp_path):
    extra = dict(cat, name=np.array(["x"] * len(cat["id"])), ra=np.zeros(len(cat["id"])))
    for i, part in enumerate(chunked(extra, 12_000)):
        pq.write_table(pa.table(part), tmp_path / f"part-{i:03d}.parquet")
    whole = ShearSums.from_table(cat, CUTS, patch="patch", weight="w")
    got = reduce_parquet(tmp_path, CUTS, patch="patch", weight="w", batch_size=2500)
    assert_same(got, whole)
    files = sorted(str(p) for p in tmp_path.glob("*.parquet"))
    assert_same(reduce_parquet(files, CUTS, patch="patch", weight="w"), whole)
    cols = required_columns(CUTS, patch="patch", weight="w")
    assert "name" not in cols and "ra" not in cols and "T_noshear" not in cols
    with pytest.raises(ValueError, match="lacks columns"):
        reduce_parquet(tmp_path, ["mfrac < 0.1 & psf_e1 > 0"], patch="patch")


def test_reduce_parquet_reads_only_needed_columns(cat, tmp_path, monkeypatch):
    import pyarrow.dataset as pads

    extra = dict(cat, psf_e1=np.zeros(len(cat["id"])), name=np.array(["x"] * len(cat["id"])))
    pq.write_table(pa.table(extra), tmp_path / "cat.parquet")
    seen = []
    original = pads.dataset

    class Spy:
        def __init__(self, ds):
            self.schema = ds.schema
            self._ds = ds

        def to_batches(self, **kwargs):
            seen.append(kwargs.get("columns"))
            return self._ds.to_batches(**kwargs)

    monkeypatch.setattr(pads, "dataset", lambda *a, **k: Spy(original(*a, **k)))
    reduce_parquet(tmp_path, ["s2n > 10 & psf_T < 1"], patch="patch", batch_size=10_000)
    cols = set(seen[0])
    assert "psf_T" in cols and "s2n_2m" in cols and "e2_1p" in cols and "patch" in cols
    assert not cols & {"psf_e1", "name", "T_noshear", "flux_1p", "w", "id"}


def _bounded_reduction(nchunk, size, npatch):
    """Reduce nchunk generated chunks one at a time; returns sums and traced peak bytes."""
    tracemalloc.start()
    try:
        sums = aggregate(
            perpartition(
                synthetic_catalog(size, seed=k, npatch=npatch), CUTS, patch="patch", npatch=npatch
            )
            for k in range(nchunk)
        )
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return sums, peak


def _chunk_bytes(size, npatch):
    return sum(v.nbytes for v in synthetic_catalog(size, seed=0, npatch=npatch).values())


def test_bounded_memory_1e6_rows_1e3_patches():
    nchunk, size, npatch = 10, 100_000, 1000
    sums, peak = _bounded_reduction(nchunk, size, npatch)
    whole_cat = {}
    parts = [synthetic_catalog(size, seed=k, npatch=npatch) for k in range(nchunk)]
    for key in parts[0]:
        whole_cat[key] = np.concatenate([p[key] for p in parts])
    whole = ShearSums.from_table(whole_cat, CUTS, patch="patch", npatch=npatch)
    assert_same(sums, whole)
    assert whole.count_total() == nchunk * size
    # memory follows the chunk, not the catalog (the catalog is 10 chunks)
    assert peak < 4 * _chunk_bytes(size, npatch), peak
    # the sums are O(patches): same size for 1e3 rows as for 1e6
    small = ShearSums.from_table(
        synthetic_catalog(1000, npatch=npatch), CUTS, patch="patch", npatch=npatch
    )
    assert small.nbytes == sums.nbytes < 2_000_000


@pytest.mark.slow
def test_bounded_memory_1e7_rows_1e3_patches():
    nchunk, size, npatch = 20, 500_000, 1000
    sums, peak = _bounded_reduction(nchunk, size, npatch)
    assert peak < 4 * _chunk_bytes(size, npatch), peak
    # the same rows reduced with another batching and order
    other = aggregate(
        perpartition(
            list(chunked(synthetic_catalog(size, seed=k, npatch=npatch), 120_000)),
            CUTS,
            patch="patch",
            npatch=npatch,
        )
        for k in reversed(range(nchunk))
    )
    assert_same(sums, other)
    assert sums.count_total() == nchunk * size
