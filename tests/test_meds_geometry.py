"""MEDS geometry: the stored layout is checked on open, one bad object is one flagged row.

A ``box_size`` or ``start_row`` that disagrees with the stored pixels for most objects
refuses the file before any work (naming file, object, column and what was expected);
one object with bad geometry (layout, Jacobian) is a row flagged ``BAD_GEOMETRY``, and
every other row is bitwise what the uncorrupted file gives.
"""

from __future__ import annotations

import pickle
import shutil

import fitsio
import galsim
import galsim.des
import numpy as np
import pytest
from meds_corrupt import (
    drop_fields,
    rewrite,
    set_card,
    set_column,
    small_batch,
)

from mcalflow import MetacalConfig, StampBatch, StampError, measure_batch
from mcalflow import flags as F
from mcalflow.io import InputError, MEDSError, MEDSFile, open_input, write_meds
from mcalflow.io import meds_layout as L
from mcalflow.stamps import pixel_jacobian
from mcalflow.testing import assert_tables_equal

N, K, STAMP, PSF = 8, 3, 24, 15
CONFIG = MetacalConfig()  # fixnoise on: noise seeded by id, so rows must still match


@pytest.fixture(scope="module")
def batch():
    return small_batch(N, STAMP, PSF)


@pytest.fixture(scope="module")
def clean(tmp_path_factory, batch):
    """The uncorrupted file and what reading and measuring it gives."""
    path = tmp_path_factory.mktemp("clean") / "clean.fits"
    write_meds(path, batch)
    got = MEDSFile(path).read_batch(0, N)
    return str(path), got, measure_batch(got, CONFIG)


@pytest.fixture
def copy(tmp_path, clean):
    path = tmp_path / "tile.fits"
    shutil.copy(clean[0], path)
    return str(path)


def _od(path):
    with fitsio.FITS(path) as f:
        return f["object_data"].read()


# --------------------------------------------------------------- writer layout
def _tiles(path):
    """True if every used stamp fills the space to the next one, the last to the end."""
    with fitsio.FITS(path) as f:
        od = f["object_data"].read()
        naxis = {e: f[e].get_dims()[0] for e in ("image_cutouts", "psf")}
    n = len(od)
    ncut = np.asarray(od["ncutout"])
    width = np.asarray(od["start_row"]).reshape(n, -1).shape[1]
    used = np.arange(width)[None, :] < ncut[:, None]
    box = np.asarray(od["box_size"])[:, None] * np.ones(width, int)
    if "psf_row_size" in od.dtype.names:
        psf = (np.asarray(od["psf_row_size"]).reshape(n, -1)
               * np.asarray(od["psf_col_size"]).reshape(n, -1))
    else:
        psf = np.asarray(od["psf_box_size"]).reshape(n, -1) ** 2 * np.ones(width, int)
    ok = True
    for ext, start, size in (("image_cutouts", od["start_row"], box**2),
                             ("psf", od["psf_start_row"], psf)):
        start = np.asarray(start).reshape(n, -1)[used]
        size = np.broadcast_to(size, used.shape)[used]
        order = np.argsort(start)
        ends = start[order] + size[order]
        ok &= bool(np.all(ends[:-1] == start[order][1:]) and ends[-1] == naxis[ext])
    return ok


def _galsim_file(path, n=3, ncut=(1, 2, 1), box=32):
    wcs = galsim.JacobianWCS(0.26, 0.02, -0.01, 0.25)
    objs = []
    for i in range(n):
        ims = [galsim.Gaussian(sigma=1.0 + 0.1 * j).drawImage(nx=box, ny=box, wcs=wcs)
               for j in range(ncut[i])]
        psfs = [galsim.Gaussian(sigma=0.5).drawImage(nx=box, ny=box, wcs=wcs)
                for _ in range(ncut[i])]
        objs.append(galsim.des.MultiExposureObject(ims, psf=psfs, id=100 + i))
    galsim.des.WriteMEDS(objs, str(path))
    return objs


def test_writers_store_stamps_back_to_back(tmp_path, clean):
    """The premise of the layout check: mcalflow's and GalSim's writers tile the arrays."""
    assert _tiles(clean[0])
    _galsim_file(tmp_path / "galsim.fits")
    assert _tiles(str(tmp_path / "galsim.fits"))


# ------------------------------------------------------- systematic mismatches
def _refused(path, *needles):
    with pytest.raises(MEDSError) as err:
        MEDSFile(path)
    msg = str(err.value)
    assert path in msg and "\n" not in msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    assert isinstance(err.value, InputError) and isinstance(err.value, ValueError)
    return msg


def test_every_box_size_wrong_is_refused(copy, batch):
    set_column(copy, "box_size", 20)
    _refused(copy, "box_size", "object 0", f"id {batch.ids[0]}", "400", str(STAMP * STAMP))


def test_box_size_too_large_everywhere_is_refused(copy, batch):
    set_column(copy, "box_size", 30)
    _refused(copy, "box_size", f"id {batch.ids[0]}")


def test_every_start_row_wrong_is_refused(copy, batch):
    set_column(copy, "start_row", np.arange(N) * STAMP * STAMP + 7)
    _refused(copy, "start_row", f"id {batch.ids[0]}")


@pytest.mark.parametrize("column, value", [("psf_row_size", 14), ("psf_col_size", 17)])
def test_every_psf_size_wrong_is_refused(copy, batch, column, value):
    set_column(copy, column, value)
    _refused(copy, column, f"id {batch.ids[0]}", str(PSF * PSF))


def test_every_psf_start_row_wrong_is_refused(copy, batch):
    set_column(copy, "psf_start_row", np.arange(N) * PSF * PSF + 3)
    _refused(copy, "psf_start_row", "psf")


@pytest.mark.parametrize("rows", [N - 1, 2])
def test_object_data_losing_rows_is_refused(copy, rows):
    """A table cut short (NAXIS2) leaves stored stamps no object describes."""
    set_card(copy, "object_data", "NAXIS2", str(rows).encode())
    _refused(copy, "image_cutouts", "lacks rows")


def test_every_jacobian_singular_is_refused(copy):
    for name in ("dudrow", "dudcol", "dvdrow", "dvdcol"):
        set_column(copy, name, 0.0)
    _refused(copy, "Jacobian", "dudrow")


# ------------------------------------------------------------ one bad object
def _naxis(path):
    with fitsio.FITS(path) as f:
        return f["image_cutouts"].get_dims()[0]


ONE_BAD = {
    "box_size_small": [("box_size", 20)],
    "box_size_large": [("box_size", 28)],
    "box_size_zero": [("box_size", 0)],
    "box_size_negative": [("box_size", -3)],
    "box_size_huge": [("box_size", 2**31 - 1)],
    "start_row_past_end": [("start_row", 10**12)],
    "start_row_negative": [("start_row", -5)],
    "start_row_misaligned": [("start_row", K * STAMP * STAMP + 7)],
    "start_row_duplicate": [("start_row", 0)],
    "psf_row_size": [("psf_row_size", 14)],
    "psf_col_size_huge": [("psf_col_size", 2**31 - 1)],
    "psf_start_row_past_end": [("psf_start_row", 10**12)],
    "jacobian_nan": [("dudrow", np.nan)],
    "jacobian_inf": [("dvdcol", np.inf)],
    "jacobian_singular": [("dudrow", 0.0), ("dudcol", 0.0), ("dvdrow", 0.0), ("dvdcol", 0.0)],
    "jacobian_rank_one": [("dudrow", 0.2), ("dudcol", 0.3), ("dvdrow", 0.4), ("dvdcol", 0.6)],
}


@pytest.mark.parametrize("case", list(ONE_BAD))
def test_one_bad_object_is_one_flagged_row(copy, clean, case):
    for column, value in ONE_BAD[case]:
        set_column(copy, column, value, index=K)
    meds = MEDSFile(copy)
    # a duplicate start: K claims object 0's pixels, and which of the two is right is unknowable
    flagged = {K, 0} if case == "start_row_duplicate" else {K}
    _, want_batch, want_table = clean
    for reader in (meds, pickle.loads(pickle.dumps(meds))):
        for lo, hi in ((0, N), (K, K + 1), (K - 1, K + 2), (K, N), (0, K), (K + 1, N)):
            got = reader.read_batch(lo, hi)
            assert len(got) == hi - lo
            for i in range(lo, hi):
                fl = got.input_flags[i - lo]
                if i in flagged:
                    assert fl & F.BAD_GEOMETRY, (i, F.flagstr(fl))
                else:
                    assert fl == 0, (i, F.flagstr(fl))
                    for name in ("image", "weight", "psf", "jacobian", "row0", "col0"):
                        np.testing.assert_array_equal(getattr(got, name)[i - lo],
                                                      getattr(want_batch, name)[i])
    table = measure_batch(meds.read_batch(0, N), CONFIG)
    assert table.num_rows == N
    flags = table.column("flags").to_numpy()
    for i in flagged:
        assert flags[i] & F.BAD_GEOMETRY
        assert np.isnan(table.column("e1_noshear").to_numpy()[i])
    assert_tables_equal(table, want_table, rows=[i for i in range(N) if i not in flagged])


def test_last_box_running_off_the_end_is_one_flagged_row(copy, clean):
    set_column(copy, "box_size", STAMP + 1, index=N - 1)
    got = MEDSFile(copy).read_batch(N - 3, N)
    np.testing.assert_array_equal(got.input_flags[:2], 0)
    assert got.input_flags[2] & F.BAD_GEOMETRY
    np.testing.assert_array_equal(got.weight[2], 0.0)
    assert got.stamp_shape == (STAMP, STAMP)  # the bad box does not set the batch shape


def test_bad_centres_are_flagged_not_raised(copy):
    set_column(copy, "cutout_row", np.nan, index=1)
    set_column(copy, "psf_cutout_col", np.nan, index=2)
    set_column(copy, "psf_cutout_row", 1e300, index=4)
    got = MEDSFile(copy).read_batch(0, N)
    for i in (1, 2, 4):
        assert got.input_flags[i] & F.CEN_OUTSIDE, i
    assert np.all(np.isfinite(got.psf_row0)) and np.all(np.isfinite(got.psf_col0))
    table = measure_batch(got, CONFIG)
    assert table.num_rows == N
    flags = table.column("flags").to_numpy()
    assert np.all(flags[[1, 2, 4]] & F.CEN_OUTSIDE) and not flags[[0, 3, 5, 6, 7]].any()


def test_ncutout_zero_is_a_flagged_row_not_a_layout_error(copy):
    set_column(copy, "ncutout", 0, index=K)
    got = MEDSFile(copy).read_batch(0, N)
    assert got.input_flags[K] & F.NO_GOOD_PIXELS
    assert not np.delete(got.input_flags, K).any()


# ------------------------------------------------- the layout check on its own
Z, M = 256, 10  # 16x16 stamps, 10 objects stored back to back in object order


def _layout(changes, naxis=M * Z):
    start, size = np.arange(M) * Z, np.full(M, Z)
    for what, k, value in changes:
        (start if what == "start" else size)[k] = value
    code = L.check_layout(start, size, naxis, sides=np.full((M, 2), 16), square=True)
    return set(np.flatnonzero(code).tolist())


@pytest.mark.parametrize("changes, flagged", [
    ([], set()),
    ([("size", 3, 144)], {3}),
    ([("size", 3, 289)], {3}),
    ([("size", 9, 289)], {9}),
    ([("size", 0, 144)], {0}),
    ([("start", 3, 10**12)], {3}),
    ([("start", 0, 7)], {0}),
    ([("start", 3, 5 * Z + 10)], {3}),  # moved into another stamp
    ([("start", 1, Z - 1), ("start", 2, 2 * Z - 1)], {1, 2}),  # two shifted together
    ([("size", 0, 289), ("size", 2, 289)], {0, 2}),  # two boxes too large
])
def test_layout_blames_the_stamps_whose_values_are_wrong(changes, flagged):
    assert _layout(changes) == flagged


@pytest.mark.parametrize("changes", [
    [("start", k, k * Z - 1) for k in (1, 2, 4)],
    [("start", k, k * Z + 426) for k in (1, 2, 3, 4)],
    [("start", 2, 0), ("size", 0, 0), ("size", 1, 0)],
    [("start", 8, 8 * Z + 1), ("start", 9, 9 * Z + 1)],
])
def test_layout_flags_at_least_every_wrong_stamp(changes):
    """Tangled corruption: innocent neighbours may be flagged, a wrong stamp never passes."""
    assert {k for _, k, _ in changes} <= _layout(changes)


@pytest.mark.parametrize("offset", [7, -7, Z, -Z])
def test_layout_shifted_as_a_whole_flags_everything(offset):
    assert _layout([("start", k, k * Z + offset) for k in range(M)]) == set(range(M))


# ------------------------------------------------------------------ StampBatch
def test_stampbatch_flags_bad_jacobians_and_replaces_them(batch):
    jac = batch.jacobian.copy()
    jac[1, 0, 0] = np.nan
    jac[2] = 0.0
    jac[4] = [[1e200, 1e200], [1e200, 1e200]]
    got = StampBatch.from_arrays(batch.image, batch.weight, batch.psf, jacobian=jac)
    bad = [1, 2, 4]
    assert np.all(got.input_flags[bad] & F.BAD_GEOMETRY)
    assert not np.delete(got.input_flags, bad).any()
    for i in bad:
        np.testing.assert_array_equal(got.jacobian[i], pixel_jacobian())
    np.testing.assert_array_equal(np.delete(got.jacobian, bad, 0), np.delete(jac, bad, 0))
    with pytest.raises(StampError, match=r"jacobian.*id 1"):
        StampBatch.from_arrays(batch.image, batch.weight, batch.psf, jacobian=jac, strict=True)
    assert F.BAD_GEOMETRY & F.INPUT_FLAGS and F.flagstr(F.BAD_GEOMETRY) == "BAD_GEOMETRY"


# ------------------------------------------------------------ unreadable tables
def test_garbage_in_object_data_header_names_the_file(copy):
    set_card(copy, "object_data", "TFORM5", b"'\xff\xfe'")
    with pytest.raises(MEDSError) as err:
        open_input(copy)
    assert copy in str(err.value) and "\n" not in str(err.value)


def test_garbage_in_extension_name_names_the_file(copy):
    set_card(copy, "psf", "EXTNAME", b"'\xff\xfe\xfd'")
    with pytest.raises(MEDSError, match="tile.fits"):
        MEDSFile(copy)


def test_garbage_bytes_in_string_columns(tmp_path, clean):
    path = str(tmp_path / "strings.fits")
    od = _od(clean[0])
    extra = np.zeros(len(od), dtype=od.dtype.descr + [("tilename", "S6")])
    for name in od.dtype.names:
        extra[name] = od[name]
    extra["tilename"] = b"\xff\xfe\x80ab"
    rewrite(clean[0], path, object_data=extra)
    with fitsio.FITS(path) as f:
        offsets = f["metadata"].get_offsets()
    with open(path, "r+b") as fh:  # garbage in the metadata string "clean.fits"
        fh.seek(offsets["data_start"])
        data = fh.read(offsets["data_end"] - offsets["data_start"])
        fh.seek(offsets["data_start"] + data.index(b"clean.fits"))
        fh.write(b"\xff\x80")
    meds = MEDSFile(path)  # the geometry never touches string columns
    np.testing.assert_array_equal(meds.read_batch(0, N).image, clean[1].image)
    with pytest.raises(MEDSError, match="strings.fits.*metadata") as err:
        meds.metadata  # noqa: B018 (a property read is the test)
    assert "\n" not in str(err.value)


def test_non_numeric_geometry_column_is_refused(tmp_path, clean):
    path = str(tmp_path / "text.fits")
    od = _od(clean[0])
    dt = [(n, "S8") if n == "dudrow" else (n, od.dtype[n]) for n in od.dtype.names]
    bad = np.zeros(len(od), dtype=dt)
    for name in od.dtype.names:
        bad[name] = od[name] if name != "dudrow" else b"0.263"
    rewrite(clean[0], path, object_data=bad)
    msg = _refused(path, "dudrow")
    assert "number" in msg or "numeric" in msg


# ----------------------------------------------------- files from other writers
def test_psf_box_size_only_and_upper_case_names(tmp_path, clean):
    """Older MEDS: the PSF described by psf_box_size alone, centred; upper-case names."""
    path = str(tmp_path / "old.fits")
    od = drop_fields(_od(clean[0]), ("psf_row_size", "psf_col_size", "psf_cutout_row",
                                     "psf_cutout_col", "ra", "dec"))
    rewrite(clean[0], path, object_data=od, extname=str.upper, drop=("bmask_cutouts",))
    got = MEDSFile(path).read_batch(0, N)
    want = clean[1]
    np.testing.assert_array_equal(got.psf, want.psf)
    np.testing.assert_array_equal(got.psf_row0, (PSF - 1) / 2)
    np.testing.assert_array_equal(got.psf_col0, (PSF - 1) / 2)
    np.testing.assert_array_equal(got.image, want.image)
    np.testing.assert_array_equal(got.jacobian, want.jacobian)
    assert got.ra is None and got.dec is None and got.bmask is None


def test_no_psf_size_column_at_all_is_refused(tmp_path, clean):
    path = str(tmp_path / "nopsfsize.fits")
    od = drop_fields(_od(clean[0]), ("psf_row_size", "psf_col_size", "psf_box_size"))
    rewrite(clean[0], path, object_data=od)
    _refused(path, "psf_box_size", "psf_row_size")
