"""The DES MEDS file layout: extension names and table dtypes, shared by writer and reader.

Per-cutout columns have shape ``(N, ncutout_max)``; mcalflow writes one cutout per
object (cutout 0 = coadd), so they are ``(N, 1)``. Note that fitsio reads a
length-1 vector column back as ``(N,)``; readers reshape with :func:`per_cutout`.
"""

from __future__ import annotations

import numpy as np

OBJECT_DATA = "object_data"
IMAGE_INFO = "image_info"
METADATA = "metadata"
IMAGE = "image_cutouts"
WEIGHT = "weight_cutouts"
SEG = "seg_cutouts"
BMASK = "bmask_cutouts"
NOISE = "noise_cutouts"
PSF = "psf"

#: extensions a MEDS file must have to be read by mcalflow
REQUIRED_EXTENSIONS = (OBJECT_DATA, IMAGE, WEIGHT, PSF)

#: object_data columns the reader needs
REQUIRED_COLUMNS = (
    "id", "ncutout", "box_size", "start_row", "cutout_row", "cutout_col",
    "dudrow", "dudcol", "dvdrow", "dvdcol",
    "psf_start_row", "psf_row_size", "psf_col_size", "psf_cutout_row", "psf_cutout_col",
)

PATH_LEN = 256  # fixed width of the image_info path strings


def object_data_dtype(ncut: int = 1, extra: list[tuple] | None = None) -> np.dtype:
    """DES ``object_data`` dtype with ``ncut`` cutouts per object plus ``extra`` fields."""
    c = (ncut,)
    fields = [
        ("id", "i8"), ("number", "i4"), ("box_size", "i4"), ("ncutout", "i4"),
        ("file_id", "i4", c), ("start_row", "i8", c),
        ("orig_row", "f8", c), ("orig_col", "f8", c),
        ("orig_start_row", "i8", c), ("orig_start_col", "i8", c),
        ("cutout_row", "f8", c), ("cutout_col", "f8", c),
        ("dudrow", "f8", c), ("dudcol", "f8", c), ("dvdrow", "f8", c), ("dvdcol", "f8", c),
        ("ra", "f8"), ("dec", "f8"),
        ("psf_box_size", "i4", c), ("psf_row_size", "i4", c), ("psf_col_size", "i4", c),
        ("psf_cutout_row", "f8", c), ("psf_cutout_col", "f8", c), ("psf_start_row", "i8", c),
    ]
    return np.dtype(fields + list(extra or []))


def image_info_dtype(extra: list[tuple] | None = None) -> np.dtype:
    """DES ``image_info`` dtype (one row per source image; row 0 is the coadd)."""
    s = f"S{PATH_LEN}"
    fields = [
        ("image_path", s), ("image_ext", "i2"), ("weight_path", s), ("weight_ext", "i2"),
        ("seg_path", s), ("seg_ext", "i2"), ("bmask_path", s), ("bmask_ext", "i2"),
        ("bkg_path", s), ("bkg_ext", "i2"), ("image_id", "i8"), ("image_flags", "i8"),
        ("magzp", "f4"), ("scale", "f4"), ("position_offset", "f8"),
    ]
    return np.dtype(fields + list(extra or []))


def per_cutout(column: np.ndarray, n: int) -> np.ndarray:
    """A per-cutout column as ``(n, ncutout_max)`` whatever shape fitsio returned."""
    return np.asarray(column).reshape(n, -1)
