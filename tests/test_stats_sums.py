"""ShearSums: sums against brute force, merging, NaN handling, netCDF round trip."""

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcalflow.config import TYPES
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import assert_sums_allclose, synthetic_catalog

CUTS = ["all", "s2n > 12 & T_ratio > 0.8", "flags == 0"]


def _cat(n=3000, seed=0, nan_fraction=0.05, npatch=7):
    cat = synthetic_catalog(n, seed=seed, npatch=npatch, nan_fraction=nan_fraction)
    cat["w"] = np.random.default_rng(seed + 1).uniform(0.5, 2.0, len(cat["id"]))
    return cat


def _subset(cat, idx):
    return {k: v[idx] for k, v in cat.items()}


def test_sums_match_brute_force():
    cat = _cat()
    s = ShearSums.from_table(cat, CUTS, patch="patch", weight="w")
    ds = s.dataset
    w = cat["w"]
    fin = {t: np.isfinite(cat[f"e1_{t}"]) & np.isfinite(cat[f"e2_{t}"]) for t in TYPES}
    for cut in CUTS:
        for t in TYPES:
            for p in ds["patch"].values:
                inp = cat["patch"] == p

                def mask(mt, cut=cut, inp=inp):
                    if cut == "all":
                        return inp.copy()
                    if cut == "flags == 0":
                        return inp & (cat[f"flags_{mt}"] == 0)
                    return inp & (cat[f"s2n_{mt}"] > 12) & (cat[f"T_ratio_{mt}"] > 0.8)

                sel = mask(t) & fin["noshear"]
                resp = mask("noshear") & fin[t]
                at = dict(patch=p, cut=cut, type=t)
                assert ds["nobj"].sel(at).item() == sel.sum()
                np.testing.assert_allclose(ds["n"].sel(at), w[sel].sum(), rtol=1e-12)
                np.testing.assert_allclose(ds["w2"].sel(at), (w[sel] ** 2).sum(), rtol=1e-12)
                np.testing.assert_allclose(ds["n_resp"].sel(at), w[resp].sum(), rtol=1e-12)
                for comp in ("e1", "e2"):
                    e_ns = cat[f"{comp}_noshear"]
                    e_t = cat[f"{comp}_{t}"]
                    atc = dict(at, comp=comp)
                    np.testing.assert_allclose(
                        ds["e_sel"].sel(atc), (w * e_ns)[sel].sum(), rtol=1e-10, atol=1e-10
                    )
                    np.testing.assert_allclose(
                        ds["ee_sel"].sel(atc), (w * e_ns**2)[sel].sum(), rtol=1e-10
                    )
                    np.testing.assert_allclose(
                        ds["e_resp"].sel(atc), (w * e_t)[resp].sum(), rtol=1e-10, atol=1e-10
                    )


def test_nan_never_poisons():
    cat = _cat(nan_fraction=0.2)
    cat["e2_noshear"][:10] = np.inf
    cat["w"][10:20] = np.nan
    s = ShearSums.from_table(cat, CUTS, patch="patch", weight="w")
    for v in s.dataset.data_vars:
        assert np.isfinite(s.dataset[v].values).all(), v
    assert s.dataset["nobj"].sel(cut="all", type="noshear").sum() == len(cat["id"]) - 20


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    nparts=st.integers(1, 8),
    weighted=st.booleans(),
    paired=st.booleans(),
)
def test_merge_equals_whole(seed, nparts, weighted, paired):
    cat = _cat(n=600, seed=seed, nan_fraction=0.1, npatch=9)
    rng = np.random.default_rng(seed)
    part = rng.integers(0, nparts, len(cat["id"]))
    cat["half"] = rng.choice(["plus", "minus"], len(cat["id"]))
    cat["z"] = rng.uniform(0, 2, len(cat["id"]))
    kw = dict(patch="patch", weight="w" if weighted else None)
    if paired:
        kw.update(half="half")
    else:
        kw.update(assoc=["z", "psf_T"])
    whole = ShearSums.from_table(cat, CUTS, **kw)
    pieces = [
        ShearSums.from_table(_subset(cat, part == k), CUTS, **kw) for k in rng.permutation(nparts)
    ]
    merged = sum(pieces)
    assert_sums_allclose(merged, whole)
    # every estimate is independent of the partition
    pd.testing.assert_frame_equal(merged.estimate(), whole.estimate(), rtol=1e-9, atol=1e-13)
    pd.testing.assert_frame_equal(
        merged.estimate(correct_selection=False),
        whole.estimate(correct_selection=False),
        rtol=1e-9,
        atol=1e-13,
    )


def test_merge_is_associative_and_commutative():
    cat = _cat()
    idx = np.array_split(np.arange(len(cat["id"])), 3)
    a, b, c = (ShearSums.from_table(_subset(cat, i), CUTS, patch="patch") for i in idx)
    assert_sums_allclose((a + b) + c, a + (b + c))
    assert_sums_allclose(a + b, b + a)
    assert_sums_allclose(a + ShearSums.empty(CUTS), a)


def test_input_types_agree():
    cat = _cat(n=500)
    ref = ShearSums.from_table(cat, CUTS, patch="patch")
    assert_sums_allclose(ShearSums.from_table(pa.table(cat), CUTS, patch="patch"), ref)
    assert_sums_allclose(ShearSums.from_table(pd.DataFrame(cat), CUTS, patch="patch"), ref)
    assert_sums_allclose(ShearSums.from_table(cat, CUTS, patch=cat["patch"]), ref)


def test_patch_none_and_npatch():
    cat = _cat(n=500, npatch=4)
    s = ShearSums.from_table(cat, CUTS)
    np.testing.assert_array_equal(s.patches, [0])
    s = ShearSums.from_table(cat, CUTS, patch="patch", npatch=10)
    np.testing.assert_array_equal(s.patches, np.arange(10))
    assert s.dataset["nobj"].sel(patch=slice(4, None)).sum() == 0
    with pytest.raises(ValueError, match="patch values"):
        ShearSums.from_table(cat, CUTS, patch="patch", npatch=3)


def test_incompatible_merges_are_refused():
    cat = _cat(n=300)
    a = ShearSums.from_table(cat, CUTS, patch="patch")
    with pytest.raises(ValueError, match="different cuts"):
        a + ShearSums.from_table(cat, CUTS[:2], patch="patch")
    with pytest.raises(ValueError, match="different steps"):
        a + ShearSums.from_table(cat, CUTS, patch="patch", step=0.02)
    with pytest.raises(ValueError, match="paired"):
        a + ShearSums.from_table(cat, CUTS, patch="patch", half="plus")


def test_halves():
    cat = _cat(n=400)
    half = np.where(np.arange(400) % 3 == 0, "minus", "plus")
    s = ShearSums.from_table(cat, CUTS, patch="patch", half=half)
    plus = ShearSums.from_table(_subset(cat, half == "plus"), CUTS, patch="patch", half="plus")
    minus = ShearSums.from_table(_subset(cat, half == "minus"), CUTS, patch="patch", half="minus")
    assert_sums_allclose(plus + minus, s)
    signs = np.where(half == "plus", 1, -1)
    assert_sums_allclose(ShearSums.from_table(cat, CUTS, patch="patch", half=signs), s)
    assert s.dataset["nobj"].sel(half="minus", cut="all", type="noshear").sum() == 134


def test_netcdf_round_trip(tmp_path):
    cat = _cat(n=800)
    cat["z"] = np.linspace(0, 2, len(cat["id"]))
    for kw in ({}, {"half": np.where(np.arange(800) % 2, "plus", "minus"), "assoc": ["z"]}):
        s = ShearSums.from_table(cat, CUTS, patch="patch", weight="w", step=0.02, **kw)
        path = tmp_path / "sums.nc"
        s.to_netcdf(path)
        back = ShearSums.open(path)
        assert back == s
        assert back.cuts == CUTS and back.step == 0.02
        assert_sums_allclose(back + back, s + s)


def test_size_independent_of_rows():
    small = ShearSums.from_table(_cat(n=100), CUTS, patch="patch", npatch=50)
    big = ShearSums.from_table(_cat(n=20000), CUTS, patch="patch", npatch=50)
    assert small.nbytes == big.nbytes


def test_adding_sums_of_one_layout_equals_the_aligned_sum():
    """The fast path (same coordinates: add the arrays) gives the numbers of xr.align + +."""
    import xarray as xr

    kw = dict(cuts=["s2n > 10", "all"], patch=np.arange(500) % 7, npatch=7, step=0.01,
              half="plus")
    a = ShearSums.from_table(synthetic_catalog(500, seed=1), **kw)
    b = ShearSums.from_table(synthetic_catalog(500, seed=2), **kw)
    x, y = xr.align(a.dataset, b.dataset, join="outer", fill_value=0)
    ref = (x + y).sortby("patch")
    ref.attrs = dict(a.dataset.attrs)
    assert (a + b).dataset.identical(ref)


def test_sums_estimates_and_netcdf_do_not_import_dask_array():
    # mcalflow._xr answers xarray's "is this a dask array?" without importing dask.array
    # (~0.35 s in every process of a run)
    import subprocess
    import sys

    code = ("import sys; from mcalflow.stats.sums import ShearSums; "
            "from mcalflow.testing import synthetic_catalog; "
            "s = ShearSums.from_table(synthetic_catalog(500, seed=1, npatch=5), ['all'], "
            "patch='patch'); s = s + s; s.estimate(); s.to_netcdf(); "
            "print('dask.array' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"


def test_xarray_still_knows_dask_arrays():
    # the lazy answer is the true one once dask.array exists: a masked dask array is
    # filled (masked -> NaN) by xr.Variable only when recognised as a dask array
    import dask.array as da
    from xarray.namedarray.pycompat import array_type

    from mcalflow._xr import LAZY_DASK, xr

    assert LAZY_DASK
    lazy = array_type("dask")
    masked = da.ma.masked_array(da.arange(4.0, chunks=2), mask=[False, True, False, False])
    for obj in (masked, da.ones(3, chunks=2)):
        assert isinstance(obj, lazy)
    for obj in (np.ones(3), np.ma.masked_array([1.0])):
        assert not isinstance(obj, lazy)
    var = xr.Variable("x", masked)
    assert var.chunks == ((2, 2),)
    np.testing.assert_array_equal(np.isnan(var.values), [False, True, False, False])
