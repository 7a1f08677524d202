"""Small MEDS files and ways to break them, shared by the MEDS geometry and fuzz tests."""

from __future__ import annotations

import fitsio
import numpy as np

from mcalflow.stamps import StampBatch
from mcalflow.testing import exponential_batch


def small_batch(n: int = 10, stamp: int = 24, psf: int = 15, seed: int = 4) -> StampBatch:
    """Noisy exponentials (``exponential_batch``) cropped to small stamps for speed."""
    full = exponential_batch(n, (0.02, 0.0), noise=5.0, seed=seed, ring=False)
    big, pbig = full.stamp_shape[0], full.psf.shape[1]
    o, p = (big - stamp) // 2, (pbig - psf) // 2
    return StampBatch.from_arrays(
        full.image[:, o : o + stamp, o : o + stamp], full.weight[:, o : o + stamp, o : o + stamp],
        full.psf[:, p : p + psf, p : p + psf], jacobian=full.jacobian, row0=full.row0 - o,
        col0=full.col0 - o, psf_row0=full.psf_row0 - p, psf_col0=full.psf_col0 - p,
        ids=full.ids,
    )


def set_column(path, name: str, value, index=None, slot: int = 0) -> None:
    """Overwrite ``object_data[name]`` (cutout ``slot`` of per-cutout columns) in place.

    ``index`` None changes every object; ``value`` may be an array (one per object).
    """
    with fitsio.FITS(str(path), "rw") as f:
        od = f["object_data"].read()
        col = od[name]
        rows = slice(None) if index is None else index
        if col.dtype.kind in "iu":  # clip to what the column can hold
            info = np.iinfo(col.dtype)
            value = np.asarray(np.clip(np.asarray(value, dtype=object), info.min, info.max),
                               dtype=col.dtype)
        if col.ndim == 2:
            col[rows, slot] = value
        else:
            col[rows] = value
        f["object_data"].write(od)


def set_card(path, ext: str | int, key: str, value: bytes) -> None:
    """Overwrite the value field (bytes 10-79) of header card ``key`` of HDU ``ext``."""
    with fitsio.FITS(str(path)) as f:
        hdu = f[ext]
        start, stop = hdu.get_offsets()["header_start"], hdu.get_offsets()["data_start"]
    with open(path, "r+b") as fh:
        fh.seek(start)
        header = fh.read(stop - start)
        for pos in range(0, len(header), 80):
            if header[pos : pos + 8].rstrip() == key.encode():
                fh.seek(start + pos + 10)
                fh.write(value[:70].ljust(70))
                return
    raise KeyError(f"{key} not in header of {ext}")


def write_pixels(path, ext: str, start: int, values) -> None:
    """Overwrite flat pixels ``start ...`` of extension ``ext`` in place."""
    with fitsio.FITS(str(path), "rw") as f:
        hdu = f[ext]
        hdu.write(np.asarray(values, dtype=hdu[0:1].dtype), start=int(start))


def rewrite(src, dst, object_data=None, extname=None, drop=()) -> None:
    """Copy a MEDS file HDU by HDU, optionally replacing ``object_data``, renaming or
    dropping extensions (``extname`` maps an old name to the written one)."""
    with fitsio.FITS(str(src)) as fin, fitsio.FITS(str(dst), "rw", clobber=True) as fout:
        for hdu in fin[1:]:
            name = hdu.get_extname()
            if name in drop:
                continue
            data = object_data if name == "object_data" and object_data is not None else hdu.read()
            fout.write(data, extname=extname(name) if extname else name)


def drop_fields(table: np.ndarray, names) -> np.ndarray:
    """``table`` without the fields ``names``."""
    keep = [n for n in table.dtype.names if n not in names]
    out = np.zeros(len(table), dtype=[(n, table.dtype[n]) for n in keep])
    for n in keep:
        out[n] = table[n]
    return out
