"""Fuzzing the MEDS reader: a corrupted file is refused with one line, or read in full.

Each case corrupts a small valid file (header cards, object_data values, pixels,
truncation, stray bytes). Either :func:`open_input` raises an :class:`InputError`
whose one-line message names the file, or every object range reads as a StampBatch of
the right length and ``measure_batch`` gives exactly one row per object; never another
exception. Where the corruption is of the layout columns or of pixel values that can
only be garbage (NaN, inf), every row is also either flagged or bitwise the row of the
uncorrupted file: nothing is silently wrong. (Rows changed together get one value or one
offset; two start rows of equal stamps swapped cannot be told from a good file.)
"""

from __future__ import annotations

import os
import pickle
import shutil
import tempfile

import fitsio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from meds_corrupt import (
    set_card,
    set_column,
    small_batch,
    write_pixels,
)

from mcalflow import MetacalConfig, measure_batch
from mcalflow.io import InputError, open_input, write_meds
from mcalflow.testing import assert_tables_equal

N, STAMP, PSF = 10, 16, 11
CONFIG = MetacalConfig()
FUZZ = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])

LAYOUT_COLUMNS = ["box_size", "start_row", "psf_start_row", "psf_row_size", "psf_col_size",
                  "ncutout"]
OTHER_COLUMNS = ["psf_box_size", "cutout_row", "cutout_col", "psf_cutout_row",
                 "psf_cutout_col", "dudrow", "dudcol", "dvdrow", "dvdcol", "id", "ra"]
INT_VALUES = [0, -1, 1, 7, -(2**31), 2**31 - 1, 2**62, -(2**62)]
FLOAT_VALUES = [np.nan, np.inf, -np.inf, 0.0, -1.0, 1e300, -1e300, 1e-300, 3.0, 1e6]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("fuzz") / "base.fits")
    write_meds(path, small_batch(N, STAMP, PSF))
    meds = open_input(path)
    with fitsio.FITS(path) as f:
        dtype = f["object_data"].read().dtype
    return path, dtype, measure_batch(meds.read_batch(0, N), CONFIG)


def _rows(draw):
    which = draw(st.sampled_from(["one", "all", "some"]))
    if which == "one":
        return draw(st.integers(0, N - 1))
    if which == "all":
        return None
    return np.array(draw(st.lists(st.integers(0, N - 1), min_size=2, max_size=4, unique=True)))


@st.composite
def corruptions(draw, dtype):
    """``(description, apply(path), strict)``: strict cases must flag what they change."""
    kind = draw(st.sampled_from(["layout", "column", "card", "pixels", "truncate", "bytes"]))
    if kind in ("layout", "column"):
        name = draw(st.sampled_from(LAYOUT_COLUMNS if kind == "layout" else OTHER_COLUMNS))
        rows = _rows(draw)
        integer = dtype[name].base.kind in "iu"
        if integer:
            value = draw(st.sampled_from(INT_VALUES) | st.integers(-3000, 3000))
            if draw(st.booleans()):  # an offset of the stored value rather than a value
                value = ("offset", value)
        else:
            value = draw(st.sampled_from(FLOAT_VALUES) | st.floats(-1e3, 1e3))

        def apply(path):
            v = value
            if isinstance(v, tuple):
                with fitsio.FITS(path) as f:
                    col = np.asarray(f["object_data"].read(columns=[name])[name]).reshape(N, -1)
                old = col[:, 0] if rows is None else col[rows, 0]
                v = np.clip(old.astype(np.int64) + v[1], -(2**62), 2**62)
            set_column(path, name, v, index=rows)
        return f"{name}[{rows}] = {value}", apply, kind == "layout"
    if kind == "card":
        ext = draw(st.sampled_from(["object_data", "image_cutouts", "weight_cutouts", "psf",
                                    "bmask_cutouts", "seg_cutouts"]))
        key = draw(st.sampled_from(["NAXIS1", "NAXIS2", "BITPIX", "NAXIS", "PCOUNT", "TFIELDS",
                                    "EXTNAME", "TFORM1", "TFORM3", "TFORM6", "TFORM13",
                                    "TTYPE3", "TTYPE6"]))
        value = draw(st.sampled_from([b"0", b"-1", b"1", b"2", b"99999999999", b"-64", b"8",
                                      b"'1E'", b"'8A'", b"'2K'", b"'1J'", b"'garbage'",
                                      b"\xff\xfe\xfd", b"'\x80\x81'", b"'IMAGE_CUTOUTS'"])
                      | st.integers(-10, 10**7).map(lambda v: str(v).encode()))

        def apply(path):
            try:
                set_card(path, ext, key, value)
            except KeyError:  # this HDU has no such card: corrupt NAXIS1 instead
                set_card(path, ext, "NAXIS1", value)
        return f"{ext}.{key} = {value!r}", apply, False
    if kind == "pixels":
        ext = draw(st.sampled_from(["image_cutouts", "weight_cutouts", "psf", "bmask_cutouts"]))
        obj = draw(st.integers(0, N - 1))
        if ext == "bmask_cutouts":
            value = draw(st.sampled_from([1, 2**30, -1]))
        else:
            value = draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1.0]))
        npix = PSF * PSF if ext == "psf" else STAMP * STAMP
        offset = draw(st.integers(0, npix - 1))
        count = draw(st.integers(1, npix - offset))

        def apply(path):
            write_pixels(path, ext, obj * npix + offset, np.full(count, value))
        # NaN/inf pixels and negative weights can only be garbage: they must be flagged;
        # a set bmask bit or a large value changes the row legitimately
        strict = ext != "bmask_cutouts" and not np.isfinite(value)
        strict |= ext == "weight_cutouts" and value < 0
        return f"{ext}[{obj}:{offset}+{count}] = {value}", apply, strict
    if kind == "truncate":
        frac = draw(st.floats(0.01, 1.0, exclude_max=True))

        def apply(path):
            size = os.path.getsize(path)
            with open(path, "r+b") as fh:
                fh.truncate(int(size * frac))
        return f"truncate to {frac:.4f}", apply, True
    pos = draw(st.integers(0, 40_000))
    junk = draw(st.binary(min_size=1, max_size=16))

    def apply(path):
        with open(path, "r+b") as fh:
            fh.seek(min(pos, os.path.getsize(path) - len(junk)))
            fh.write(junk)
    return f"bytes at {pos} = {junk!r}", apply, False


@st.composite
def cases(draw, dtype):
    first = draw(corruptions(dtype))
    if draw(st.integers(0, 3)) == 0:  # now and then two at once
        second = draw(corruptions(dtype))
        return ([first[0], second[0]], [first[1], second[1]], first[2] and second[2])
    return [first[0]], [first[1]], first[2]


def test_fuzzed_meds_is_refused_or_read_in_full(base):
    path0, dtype, clean = base

    @FUZZ
    @given(case=cases(dtype), split=st.integers(1, N - 1))
    def run(case, split):
        what, applies, strict = case
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "tile.fits")
            shutil.copy(path0, path)
            for apply in applies:
                try:
                    apply(path)
                except (OSError, ValueError, KeyError, IndexError, UnicodeDecodeError):
                    strict = False  # an earlier corruption broke what this one edits
            try:
                meds = open_input(path)
            except InputError as err:
                msg = str(err)
                assert path in msg and "\n" not in msg, (what, msg)
                return
            assert len(meds) == N, what
            whole = meds.read_batch(0, N)
            again = pickle.loads(pickle.dumps(meds))
            parts = [again.read_batch(0, split), meds.read_batch(split, N)]
            assert len(whole) == N and [len(p) for p in parts] == [split, N - split], what
            np.testing.assert_array_equal(np.concatenate([p.input_flags for p in parts]),
                                          whole.input_flags, err_msg=str(what))
            table = measure_batch(whole, CONFIG)
            assert table.num_rows == N, what
            if strict:
                flags = table.column("flags").to_numpy()
                assert_tables_equal(table, clean, rows=np.flatnonzero(flags == 0))

    run()
