"""mcalflow.io: MEDS validity and round trips, Zarr store, inputs, catalog parts."""

from __future__ import annotations

import os
import pickle

import fitsio
import numpy as np
import pyarrow as pa
import pytest

from mcalflow import flags as F
from mcalflow.io import (
    InMemoryStamps,
    InputError,
    MEDSError,
    MEDSFile,
    MEDSWriter,
    ZarrStamps,
    expand_inputs,
    open_input,
    part_name,
    read_catalog,
    write_meds,
    write_part,
    write_zarr,
)
from mcalflow.schema import catalog_schema
from mcalflow.stamps import StampBatch
from mcalflow.testing import assert_batches_equal

N, BOX, PSF_SHAPE = 23, 16, (9, 11)


def make_batch(n=N, box=BOX, psf_shape=PSF_SHAPE, seed=1, noise=True, bmask=True, patch=True):
    rng = np.random.default_rng(seed)
    jac = np.array([[0.26, 0.01], [-0.02, 0.25]]) + rng.normal(0, 0.01, (n, 2, 2))
    return StampBatch.from_arrays(
        rng.normal(size=(n, box, box)) + 1.0,
        rng.uniform(1, 2, (n, box, box)),
        rng.uniform(0.1, 1.0, (n,) + psf_shape),
        jacobian=jac,
        row0=rng.uniform(box / 2 - 1.5, box / 2 + 0.5, n),
        col0=rng.uniform(box / 2 - 1.5, box / 2 + 0.5, n),
        psf_row0=rng.uniform(3.5, 4.5, n),
        psf_col0=rng.uniform(4.5, 5.5, n),
        bmask=rng.integers(0, 4, (n, box, box)) if bmask else None,
        ids=rng.choice(10**9, n, replace=False) + 10**10,
        noise=rng.normal(size=(n, box, box)) if noise else None,
        ra=rng.uniform(0, 360, n),
        dec=rng.uniform(-60, 0, n),
        patch=rng.integers(0, 7, n) if patch else None,
    )


@pytest.fixture(scope="module")
def batch():
    return make_batch()


@pytest.fixture
def meds_path(tmp_path, batch):
    path = tmp_path / "tile.fits"
    seg = np.arange(N * BOX * BOX, dtype=np.int32).reshape(N, BOX, BOX) % 5
    write_meds(path, batch, seg=seg, metadata={"seed": 42, "band": "r", "sky": 1.25})
    return str(path)


# ----------------------------------------------------------------- MEDS validity
def test_plain_fitsio_reader_gets_back_pixels_geometry_and_psf(meds_path, batch):
    """Read the file as any DES MEDS consumer would, with fitsio only."""
    with fitsio.FITS(meds_path) as f:
        od = f["object_data"].read()
        for i in range(N):
            box = od["box_size"][i]
            sr = np.ravel(od["start_row"][i])[0]
            cut = slice(sr, sr + box * box)
            for ext, want in (("image_cutouts", batch.image), ("weight_cutouts", batch.weight),
                              ("noise_cutouts", batch.noise), ("bmask_cutouts", batch.bmask)):
                np.testing.assert_array_equal(f[ext][cut].reshape(box, box), want[i], err_msg=ext)
            py = np.ravel(od["psf_row_size"][i])[0]
            px = np.ravel(od["psf_col_size"][i])[0]
            ps = np.ravel(od["psf_start_row"][i])[0]
            np.testing.assert_array_equal(f["psf"][ps : ps + py * px].reshape(py, px), batch.psf[i])
        seg = f["seg_cutouts"].read().reshape(N, BOX, BOX)
    np.testing.assert_array_equal(seg, np.arange(N * BOX * BOX).reshape(N, BOX, BOX) % 5)

    def c0(name):
        return np.asarray(od[name]).reshape(N, -1)[:, 0]

    np.testing.assert_array_equal(od["id"], batch.ids)
    np.testing.assert_array_equal(od["ncutout"], 1)
    np.testing.assert_array_equal(od["box_size"], BOX)
    np.testing.assert_array_equal(od["number"], np.arange(1, N + 1))
    jac = np.stack([[c0("dudrow"), c0("dudcol")], [c0("dvdrow"), c0("dvdcol")]]).transpose(2, 0, 1)
    np.testing.assert_array_equal(jac, batch.jacobian)
    assert np.all(batch.jacobian[:, 0, 1] != 0)  # the test really is non-diagonal
    np.testing.assert_array_equal(c0("cutout_row"), batch.row0)
    np.testing.assert_array_equal(c0("cutout_col"), batch.col0)
    np.testing.assert_array_equal(c0("psf_cutout_row"), batch.psf_row0)
    np.testing.assert_array_equal(c0("psf_cutout_col"), batch.psf_col0)
    np.testing.assert_array_equal(od["ra"], batch.ra)
    np.testing.assert_array_equal(od["dec"], batch.dec)
    np.testing.assert_array_equal(od["patch"], batch.patch)


DES_OBJECT_COLUMNS = {
    "id": "i8", "number": "i4", "box_size": "i4", "ncutout": "i4", "file_id": "i4",
    "start_row": "i8", "orig_row": "f8", "orig_col": "f8", "orig_start_row": "i8",
    "orig_start_col": "i8", "cutout_row": "f8", "cutout_col": "f8", "dudrow": "f8",
    "dudcol": "f8", "dvdrow": "f8", "dvdcol": "f8", "ra": "f8", "dec": "f8",
    "psf_box_size": "i4", "psf_row_size": "i4", "psf_col_size": "i4",
    "psf_cutout_row": "f8", "psf_cutout_col": "f8", "psf_start_row": "i8",
}


def test_extensions_and_des_dtypes(meds_path):
    with fitsio.FITS(meds_path) as f:
        names = [hdu.get_extname() for hdu in f]
        for ext in ("object_data", "image_info", "metadata", "image_cutouts",
                    "weight_cutouts", "seg_cutouts", "bmask_cutouts", "noise_cutouts", "psf"):
            assert ext in names, ext
        od = f["object_data"].read()
        for name, code in DES_OBJECT_COLUMNS.items():
            assert name in od.dtype.names, name
            assert od.dtype[name].base.newbyteorder("=") == np.dtype(code), name
        hdr = f["object_data"].read_header()
        forms = {hdr[f"TTYPE{k}"]: hdr[f"TFORM{k}"] for k in range(1, hdr["TFIELDS"] + 1)}
        assert forms["start_row"] == "1K" and forms["dudrow"] == "1D"  # (N, 1) per-cutout
        info = f["image_info"].read()
        for name in ("image_path", "image_ext", "weight_path", "weight_ext", "seg_path",
                     "bmask_path", "magzp", "scale", "position_offset"):
            assert name in info.dtype.names, name
        assert len(info) == 1 and info["position_offset"][0] == 1.0
        meta = f["metadata"].read()
        for name in ("magzp_ref", "DESDATA", "cutout_file", "medsconf", "seed", "band", "sky"):
            assert name in meta.dtype.names, name
        assert f["image_cutouts"].read().dtype == np.float64
        assert f["seg_cutouts"].read().dtype == np.int32
        assert f["bmask_cutouts"].read().dtype == np.int32
        assert f["psf"].get_dims() == [N * PSF_SHAPE[0] * PSF_SHAPE[1]]
    m = MEDSFile(meds_path).metadata
    assert (m["seed"], m["band"], m["sky"]) == (42, "r", 1.25)
    assert m["cutout_file"] == "tile.fits"


@pytest.mark.parametrize("sl", [slice(3, 17), slice(0, N), slice(N - 1, N), slice(0, 1)])
def test_medsfile_round_trip_exact(meds_path, batch, sl):
    meds = pickle.loads(pickle.dumps(MEDSFile(meds_path)))  # Dask ships it to workers
    assert len(meds) == N and meds.name == "tile"
    assert_batches_equal(meds.read_batch(sl.start, sl.stop), batch.subset(sl))


def test_round_trip_without_optional_arrays(tmp_path):
    b = make_batch(noise=False, bmask=False, patch=False, psf_shape=(13, 13))
    write_meds(tmp_path / "plain.fits", b)
    got = MEDSFile(tmp_path / "plain.fits").read_batch(2, 9)
    assert got.noise is None and got.patch is None
    # bmask_cutouts is always written for DES readers; without a bmask it is zero
    np.testing.assert_array_equal(got.bmask, 0)
    assert_batches_equal(got.with_arrays(bmask=None), b.subset(slice(2, 9)))


def test_f4_pixels(tmp_path, batch):
    write_meds(tmp_path / "f4.fits", batch, pixel_dtype="f4")
    with fitsio.FITS(tmp_path / "f4.fits") as f:
        assert f["image_cutouts"].read().dtype == np.float32
    got = MEDSFile(tmp_path / "f4.fits").read_batch(0, N)
    np.testing.assert_array_equal(got.image, batch.image.astype(np.float32))


def test_missing_cutout_is_flagged_row(meds_path, batch):
    got = MEDSFile(meds_path).read_batch(4, 10, cutout=1)
    assert len(got) == 6
    np.testing.assert_array_equal(got.ids, batch.ids[4:10])
    np.testing.assert_array_equal(got.weight, 0.0)
    assert np.all(got.input_flags & F.NO_GOOD_PIXELS)


def _write_des_multi_epoch(path, rng):
    """A hand-made DES-like MEDS: 2 cutouts per object, mixed box sizes, interleaved."""
    boxes, ncut = np.array([8, 12, 8]), np.array([2, 1, 2])
    psf_shape = (5, 7)
    dt = [("id", "i8"), ("box_size", "i4"), ("ncutout", "i4"), ("start_row", "i8", 2),
          ("cutout_row", "f8", 2), ("cutout_col", "f8", 2)]
    dt += [(c, "f8", 2) for c in ("dudrow", "dudcol", "dvdrow", "dvdcol")]
    dt += [("psf_start_row", "i8", 2), ("psf_row_size", "i4", 2), ("psf_col_size", "i4", 2),
           ("psf_cutout_row", "f8", 2), ("psf_cutout_col", "f8", 2)]
    od = np.zeros(3, dt)
    od["id"], od["box_size"], od["ncutout"] = [5, 6, 7], boxes, ncut
    pix, psfs, row, prow, stamps = [], [], 0, 0, {}
    for i in range(3):
        for j in range(ncut[i]):
            im = rng.normal(size=(boxes[i], boxes[i]))
            ps = rng.uniform(0.1, 1, psf_shape)
            ps /= ps.sum()
            stamps[i, j] = (im, ps)
            od["start_row"][i, j], od["psf_start_row"][i, j] = row, prow
            od["cutout_row"][i, j] = od["cutout_col"][i, j] = (boxes[i] - 1) / 2 + 0.25 * j
            od["psf_cutout_row"][i, j], od["psf_cutout_col"][i, j] = 2.0, 3.0
            od["psf_row_size"][i, j], od["psf_col_size"][i, j] = psf_shape
            od["dudrow"][i, j] = od["dvdcol"][i, j] = 0.263 + 0.001 * j
            od["dudcol"][i, j] = 0.002
            pix.append(im.ravel())
            psfs.append(ps.ravel())
            row, prow = row + im.size, prow + ps.size
    flat = np.concatenate(pix)
    with fitsio.FITS(path, "rw", clobber=True) as f:
        f.write(od, extname="object_data")
        f.write(flat, extname="image_cutouts")
        f.write(np.ones_like(flat), extname="weight_cutouts")
        f.write(np.zeros(flat.size, "i4"), extname="bmask_cutouts")
        f.write(np.concatenate(psfs), extname="psf")
    return stamps


def test_des_multi_epoch_layout(tmp_path):
    rng = np.random.default_rng(3)
    stamps = _write_des_multi_epoch(tmp_path / "des.fits", rng)
    meds = MEDSFile(tmp_path / "des.fits")
    b0 = meds.read_batch(0, 3, cutout=0)
    assert b0.stamp_shape == (12, 12)  # padded to the largest box, centred
    np.testing.assert_array_equal(b0.image[0, 2:10, 2:10], stamps[0, 0][0])
    np.testing.assert_array_equal(b0.weight[0, :2], 0.0)
    np.testing.assert_array_equal(b0.image[1], stamps[1, 0][0])
    assert b0.row0[0] == 3.5 + 2 and b0.row0[1] == 5.5
    b1 = meds.read_batch(0, 3, cutout=1)
    assert b1.stamp_shape == (8, 8)
    np.testing.assert_array_equal(b1.image[2], stamps[2, 1][0])
    np.testing.assert_array_equal(b1.psf[2], stamps[2, 1][1])
    assert b1.jacobian[2, 0, 0] == 0.264 and b1.jacobian[2, 0, 1] == 0.002
    assert b1.input_flags[1] & F.NO_GOOD_PIXELS and not b1.input_flags[[0, 2]].any()
    assert meds.metadata == {}


# ------------------------------------------------------------ incremental writing
def _hdu_arrays(path):
    with fitsio.FITS(path) as f:
        return {h.get_extname(): h.read() for h in f if h.has_data()}


def test_chunked_write_equals_write_at_once(tmp_path, batch):
    write_meds(tmp_path / "once.fits", batch)
    with MEDSWriter(tmp_path / "chunks.fits", N, BOX, PSF_SHAPE, has_noise=True,
                    has_bmask=True, has_patch=True) as w:
        for start in (14, 0, 7):  # out of order on purpose
            w.write(start, batch.subset(slice(start, min(start + 7, N))))
        w.write(21, batch.subset(slice(21, N)))
    once, chunks = _hdu_arrays(tmp_path / "once.fits"), _hdu_arrays(tmp_path / "chunks.fits")
    assert once.keys() == chunks.keys()
    for ext in once:
        if ext in ("metadata", "image_info"):  # they record the file name
            continue
        assert once[ext].dtype == chunks[ext].dtype, ext
        assert once[ext].tobytes() == chunks[ext].tobytes(), ext


def test_object_data_prefill_in_blocks(tmp_path, batch, monkeypatch):
    from mcalflow.io import meds_write

    monkeypatch.setattr(meds_write, "_INIT_BLOCK", 5)  # exercise the appended row blocks
    write_meds(tmp_path / "blocks.fits", batch)
    assert_batches_equal(MEDSFile(tmp_path / "blocks.fits").read_batch(0, N), batch)


def test_tile_compressed_meds(tmp_path, meds_path, batch):
    """fpack-style .fits.fz (lossless GZIP tiles) reads through the same slices."""
    path = str(tmp_path / "tile.fits.fz")
    with fitsio.FITS(meds_path) as src, fitsio.FITS(path, "rw", clobber=True) as dst:
        for hdu in src[1:]:
            kw = {"compress": "GZIP_2", "qlevel": None} if hdu.get_exttype() == "IMAGE_HDU" else {}
            dst.write(hdu.read(), extname=hdu.get_extname(), **kw)
    meds = open_input(path)
    assert isinstance(meds, MEDSFile) and meds.name == "tile"
    assert_batches_equal(meds.read_batch(5, 12), batch.subset(slice(5, 12)))


def test_incomplete_write_leaves_nothing(tmp_path, batch):
    with pytest.raises(MEDSError, match="never written"):
        with MEDSWriter(tmp_path / "part.fits", N, BOX, PSF_SHAPE, has_noise=True,
                        has_patch=True) as w:
            w.write(0, batch.subset(slice(0, 5)))
    assert os.listdir(tmp_path) == []


def test_writer_rejects_non_square_and_existing(tmp_path, batch):
    rect = make_batch(n=3, box=16).with_arrays(image=np.zeros((3, 16, 18)))
    with pytest.raises(MEDSError, match="square"):
        write_meds(tmp_path / "rect.fits", rect)
    write_meds(tmp_path / "a.fits", batch)
    with pytest.raises(FileExistsError, match="a.fits"):
        write_meds(tmp_path / "a.fits", batch)
    write_meds(tmp_path / "a.fits", batch, overwrite=True)


# --------------------------------------------------------------------- bad input
def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.fits"):
        MEDSFile(tmp_path / "nope.fits")
    with pytest.raises(FileNotFoundError, match="nope.fits"):
        open_input(tmp_path / "nope.fits")


@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_meds(meds_path, keep):
    data = open(meds_path, "rb").read()
    with open(meds_path, "wb") as fh:
        fh.write(data[: int(len(data) * keep)])
    with pytest.raises(MEDSError, match="truncated") as err:
        MEDSFile(meds_path)
    assert meds_path in str(err.value)


def test_meds_without_psf(tmp_path, meds_path):
    path = str(tmp_path / "nopsf.fits")
    with fitsio.FITS(meds_path) as src, fitsio.FITS(path, "rw", clobber=True) as dst:
        for hdu in src[1:]:
            if hdu.get_extname() != "psf":
                dst.write(hdu.read(), extname=hdu.get_extname())
    with pytest.raises(MEDSError, match="psf") as err:
        open_input(path)
    assert "nopsf.fits" in str(err.value) and "missing" in str(err.value)


def test_non_fits_file(tmp_path):
    path = tmp_path / "notes.fits"
    path.write_text("this is not a FITS file\n" * 200)
    with pytest.raises(MEDSError, match="not a FITS file"):
        MEDSFile(path)
    other = tmp_path / "notes.txt"
    other.write_text("hello")
    with pytest.raises(InputError, match="unrecognised input format"):
        open_input(other)
    with pytest.raises(InputError, match="not a Zarr store"):
        open_input(tmp_path)


def test_bad_ranges(meds_path):
    meds = MEDSFile(meds_path)
    for start, stop in ((5, 5), (-1, 3), (0, N + 1), (7, 3)):
        with pytest.raises(IndexError):
            meds.read_batch(start, stop)


# -------------------------------------------------------------------------- zarr
def test_zarr_round_trip_exact(tmp_path, batch):
    path = tmp_path / "stamps.zarr"
    write_zarr(path, batch, chunk=5)
    store = pickle.loads(pickle.dumps(ZarrStamps(path)))
    assert len(store) == N and store.name == "stamps"
    for sl in (slice(0, N), slice(3, 17), slice(22, 23)):
        assert_batches_equal(store.read_batch(sl.start, sl.stop), batch.subset(sl))
    import xarray as xr

    ds = xr.open_zarr(path, consolidated=False)
    assert ds["image"].dims == ("obj", "y", "x") and ds["psf"].dims == ("obj", "py", "px")
    assert ds["jacobian"].dims[0] == "obj" and ds["jacobian"].shape[1:] == (2, 2)
    assert ds["image"].encoding["chunks"] == (5, BOX, BOX)
    assert ds["id"].encoding["chunks"] == (5,)


def test_zarr_append_and_optional(tmp_path):
    a = make_batch(n=6, seed=2, noise=False, bmask=False, patch=False)
    b = make_batch(n=4, seed=3, noise=False, bmask=False, patch=False)
    path = tmp_path / "grow.zarr"
    write_zarr(path, a, chunk=4)
    write_zarr(path, b, append=True)
    store = open_input(path)
    assert isinstance(store, ZarrStamps) and len(store) == 10
    got = store.read_batch(0, 10)
    assert got.bmask is None and got.noise is None and got.patch is None
    assert_batches_equal(got, StampBatch.concat([a, b]))
    with pytest.raises(FileExistsError):
        write_zarr(path, a)


# ------------------------------------------------------------------------ inputs
def test_in_memory_slices(batch):
    src = InMemoryStamps(batch, name="sim")
    assert len(src) == N and src.name == "sim"
    assert_batches_equal(src.read_batch(3, 17), batch.subset(slice(3, 17)))
    with pytest.raises(IndexError):
        src.read_batch(0, N + 1)


def test_open_input_sniffs_content(tmp_path, meds_path, batch):
    odd = tmp_path / "tile.dat"
    os.rename(meds_path, odd)
    assert isinstance(open_input(odd), MEDSFile)
    write_zarr(tmp_path / "store_without_suffix", batch)
    assert isinstance(open_input(tmp_path / "store_without_suffix"), ZarrStamps)
    src = InMemoryStamps(batch)
    assert open_input(src) is src


def test_expand_inputs(tmp_path):
    for name in ("b.fits", "a.fits", "c.zarr"):
        (tmp_path / name).write_text("x")
    got = expand_inputs([str(tmp_path / "*.fits"), tmp_path / "c.zarr", str(tmp_path / "a.fits")])
    assert got == sorted(str(tmp_path / n) for n in ("a.fits", "b.fits", "c.zarr"))
    with pytest.raises(FileNotFoundError, match=r"\*\.hdf"):
        expand_inputs([str(tmp_path / "*.hdf")])
    with pytest.raises(FileNotFoundError, match="missing.fits"):
        expand_inputs([str(tmp_path / "a.fits"), str(tmp_path / "missing.fits")])


# ----------------------------------------------------------------------- catalog
def _table(ids, int32_ra=False):
    schema = catalog_schema()
    cols = {}
    for field in schema:
        if pa.types.is_integer(field.type):
            cols[field.name] = pa.array(np.asarray(ids) % 3, pa.int32())
        else:
            cols[field.name] = pa.array(np.asarray(ids) * 0.5)
    cols["id"] = pa.array(ids, pa.int32())
    return pa.table(cols)


def test_part_name():
    assert part_name("/data/DES0001-2345_r.fits.fz", 1200) == "DES0001-2345_r-0000001200.parquet"
    assert part_name("my tile[1].zarr", 0) == "my_tile_1_-0000000000.parquet"
    assert part_name("x.fits", 5) < part_name("x.fits", 40)


def test_write_part_atomic_and_schema(tmp_path):
    out = tmp_path / "cat"
    write_part(_table([4, 5]), out / part_name("t.fits", 4))
    write_part(_table([0, 1, 2, 3]), out / part_name("t.fits", 0))
    assert sorted(os.listdir(out)) == [part_name("t.fits", 0), part_name("t.fits", 4)]
    cat = read_catalog(out)
    assert cat.schema.equals(catalog_schema(), check_metadata=True)
    assert cat["id"].to_pylist() == [0, 1, 2, 3, 4, 5]
    assert read_catalog(out, columns=["id", "e1_1p"]).column_names == ["id", "e1_1p"]
    assert read_catalog(sorted(out.iterdir(), reverse=True))["id"].to_pylist() == list(range(6))


def test_write_part_rejects_bad_tables(tmp_path):
    table = _table([1, 2])
    with pytest.raises(ValueError, match="e1_2m"):
        write_part(table.drop_columns(["e1_2m"]), tmp_path / "bad.parquet")
    with pytest.raises(ValueError, match="bogus"):
        write_part(table.append_column("bogus", pa.array([1, 2])), tmp_path / "bad.parquet")
    bad_type = table.set_column(0, "id", pa.array(["a", "b"]))
    with pytest.raises(ValueError, match="cast"):
        write_part(bad_type, tmp_path / "bad.parquet")
    assert os.listdir(tmp_path) == []
