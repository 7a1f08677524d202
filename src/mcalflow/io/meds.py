"""Lazy, picklable reader of DES-style MEDS files.

A :class:`MEDSFile` stores only the path and a few validated facts; every
:meth:`MEDSFile.read_batch` opens its own ``fitsio.FITS`` handle (handles cannot be
pickled, so Dask tasks must open their own) and reads only the rows and pixel ranges
it needs.

Opening checks the headers; the stored layout is checked once per reader (one read
of the geometry columns of ``object_data``), at open or, with ``check_layout=False``,
by :meth:`MEDSFile.check_layout` or the first read. A file whose ``box_size``,
``start_row``, PSF sizes or Jacobians disagree with its pixels for most objects is
refused with a :class:`MEDSError`; the few objects that disagree are remembered (O(bad
objects), so the reader stays cheap to pickle) and become rows flagged ``BAD_GEOMETRY``.
The planner of a survey opens headers only and checks layouts on the workers, since the
layout read costs ~20 ms per 50 000 objects and a survey has thousands of files.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass, replace

import fitsio
import numpy as np

from mcalflow import flags as F
from mcalflow.errors import InputNotFoundError, MEDSError
from mcalflow.io import meds_layout as L
from mcalflow.io.protocol import check_range, input_stem
from mcalflow.stamps import MIN_STAMP, StampBatch, bad_jacobians, pixel_jacobian

_FITS_BLOCK = 2880
_GAP_FACTOR = 2.0  # read one contiguous span if it is at most this much larger than needed


class MEDSFile:
    """A MEDS file opened lazily and validated on construction.

    Parameters
    ----------
    path : str or os.PathLike
        The MEDS file.
    check_layout : bool
        Check the layout now (default). False checks the headers only; the layout is
        then checked by :meth:`check_layout`, or by the first :meth:`read_batch`.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    MEDSError
        If it is not FITS, is truncated or unreadable, lacks ``object_data``, the
        cutout extensions, ``psf`` or a required ``object_data`` column, or if its
        layout (``box_size``, ``start_row``, PSF sizes) or Jacobians disagree with
        the stored pixels for most objects.
    """

    def __init__(self, path: str | os.PathLike, check_layout: bool = True):
        self.path = os.fspath(path)
        self._info = _validate(self.path, layout=check_layout)
        self._metadata: dict | None = None

    @property
    def layout_checked(self) -> bool:
        """Whether the layout of ``object_data`` has been checked against the pixels."""
        return self._info.checked

    def check_layout(self) -> MEDSFile:
        """Check the layout (once; later calls return at once) and return the reader.

        Raises
        ------
        MEDSError
            As the constructor, for a layout that disagrees with the pixels.
        """
        if not self._info.checked:
            self._info = _check_file_geometry(self.path, self._info)
        return self

    @property
    def name(self) -> str:
        """File name without directory and ``.fits`` suffix."""
        return input_stem(self.path)

    def __len__(self) -> int:
        return self._info.n

    def __repr__(self) -> str:
        return f"MEDSFile({self.path!r}, n={self._info.n})"

    @property
    def has_noise(self) -> bool:
        """Whether the file has ``noise_cutouts``."""
        return L.NOISE in self._info.extensions

    @property
    def metadata(self) -> dict:
        """The one-row ``metadata`` table as ``{column: python scalar}`` (empty if absent).

        Raises
        ------
        MEDSError
            If the table cannot be read (fitsio refuses strings that are not ASCII).
        """
        if self._metadata is None:
            meta = {}
            if L.METADATA in self._info.extensions:
                with _reading(self.path, "the metadata table"), fitsio.FITS(self.path) as f:
                    row = f[L.METADATA].read()
                if len(row):
                    for key in row.dtype.names:
                        value = row[key][0]
                        if isinstance(value, bytes):
                            value = value.decode(errors="replace").rstrip()
                        elif isinstance(value, np.generic):
                            value = value.item()
                        meta[key] = value
            self._metadata = meta
        return dict(self._metadata)

    @property
    def has_patch(self) -> bool:
        """Whether ``object_data`` has a ``patch`` column."""
        return "patch" in self._info.columns

    def positions(self, rows=None) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
        """``(ra, dec, has_patch)`` of objects ``rows`` (default all; None where absent)."""
        cols = [c for c in ("ra", "dec") if c in self._info.columns]
        ra = dec = None
        if len(cols) == 2:
            with fitsio.FITS(self.path) as f:
                od = f[L.OBJECT_DATA].read(columns=cols, rows=rows)
            ra, dec = od["ra"].astype(np.float64), od["dec"].astype(np.float64)
        return ra, dec, self.has_patch

    def read_batch(self, start: int, stop: int, cutout: int = 0) -> StampBatch:
        """Objects ``start <= i < stop``, cutout ``cutout`` of each, as a StampBatch.

        Objects with ``ncutout <= cutout`` are kept as rows with zero weight (flagged
        ``NO_GOOD_PIXELS`` by StampBatch). Stamps of different ``box_size`` (or PSF
        sizes) within the range are zero-padded, centred, to the largest one with
        zero weight in the padding and centres shifted to match. A stamp whose layout
        disagrees with the stored pixels (found on open) or that cannot be read is
        not read: zero image and weight, and ``BAD_GEOMETRY``; the same for a PSF
        (zero PSF, ``BAD_GEOMETRY`` and ``BAD_PSF``).

        Parameters
        ----------
        start, stop : int
            Half-open object range.
        cutout : int
            Cutout index; 0 is the coadd.

        Returns
        -------
        StampBatch
        """
        info = self.check_layout()._info
        start, stop = check_range(start, stop, info.n, self.path)
        if cutout < 0:
            raise IndexError(f"{self.path}: cutout index must be >= 0, got {cutout}")
        n = stop - start
        cols = info.read_columns + [c for c in ("ra", "dec", "patch") if c in info.columns]
        with fitsio.FITS(self.path) as f:
            od = f[L.OBJECT_DATA].read(columns=cols, rows=np.arange(start, stop))
            geo = _Geometry(od, n, info)
            ok = (geo.ncut > cutout) & (cutout < info.width)
            c = min(cutout, info.width - 1)
            keys = np.arange(start, stop, dtype=np.int64) * info.width + c

            img_size = geo.image_size[:, c]
            img_ok = ok & ~L.member(keys, info.bad_image)
            img_ok &= _inside(geo.start[:, c], img_size, info.image_naxis)
            box = geo.box
            bmax = max(int(box[img_ok].max()) if img_ok.any() else info.fallback_box, MIN_STAMP)
            shapes = np.where(img_ok[:, None], np.stack([box, box], axis=1), 0)
            reader = _StampReader(self.path, geo.start[:, c], shapes, img_ok, (bmax, bmax))
            image = reader.read(f[L.IMAGE], np.float64)
            weight = reader.read(f[L.WEIGHT], np.float64)
            bmask = reader.read(f[L.BMASK], np.int32) if L.BMASK in info.extensions else None
            noise = reader.read(f[L.NOISE], np.float64) if self.has_noise else None
            img_ok &= ~reader.failed

            psf_shapes = np.stack([geo.psf_rows[:, c], geo.psf_cols[:, c]], axis=1)
            psf_ok = ok & ~L.member(keys, info.bad_psf)
            psf_ok &= _inside(geo.psf_start[:, c], geo.psf_size[:, c], info.psf_naxis)
            psf_shapes = np.where(psf_ok[:, None], psf_shapes, 0)
            pmax = (tuple(int(v) for v in psf_shapes[psf_ok].max(0)) if psf_ok.any()
                    else info.fallback_psf)
            pmax = tuple(max(v, MIN_STAMP) for v in pmax)
            preader = _StampReader(self.path, geo.psf_start[:, c], psf_shapes, psf_ok, pmax)
            psf = preader.read(f[L.PSF], np.float64)
            psf_ok &= ~preader.failed

        for arr in (image, weight, bmask, noise):
            if arr is not None:
                arr[reader.failed] = 0
        psf[preader.failed] = 0.0
        jac = np.empty((n, 2, 2))
        for (i, j), name in np.ndenumerate(np.array(L.JACOBIAN_COLUMNS)):
            jac[:, i, j] = geo.float_column(name, c)
        # missing or unread cutouts have junk geometry: give them a harmless one
        jac[~img_ok] = pixel_jacobian()
        row0 = np.where(img_ok, geo.float_column("cutout_row", c) + reader.offset[:, 0],
                        (bmax - 1) / 2)
        col0 = np.where(img_ok, geo.float_column("cutout_col", c) + reader.offset[:, 1],
                        (bmax - 1) / 2)
        prow, pcol = geo.psf_centre(c)
        prow0 = np.where(psf_ok, prow + preader.offset[:, 0], (pmax[0] - 1) / 2)
        pcol0 = np.where(psf_ok, pcol + preader.offset[:, 1], (pmax[1] - 1) / 2)
        flags = np.where(ok & ~(img_ok & psf_ok), F.BAD_GEOMETRY, 0).astype(np.int64)

        return StampBatch.from_arrays(
            image, weight, psf, jacobian=jac, row0=row0, col0=col0, psf_row0=prow0,
            psf_col0=pcol0, bmask=bmask, ids=np.asarray(od["id"], dtype=np.int64), noise=noise,
            ra=od["ra"] if "ra" in cols else None, dec=od["dec"] if "dec" in cols else None,
            patch=od["patch"] if "patch" in cols else None, flags=flags,
        )


class _StampReader:
    """Read stamps at given flat offsets, padding each to a common shape.

    Reads one contiguous span of the flat array when the wanted pixels fill most of
    it (the usual case: consecutive objects), otherwise one read per stamp. A stamp
    that cannot be read is left zero and marked in ``failed``.
    """

    def __init__(self, path: str, starts: np.ndarray, shapes: np.ndarray, ok: np.ndarray,
                 out_shape):
        self.path = path
        self.starts, self.shapes, self.ok = starts, shapes, ok
        self.out_shape = tuple(int(v) for v in out_shape)
        self.failed = np.zeros(len(starts), dtype=bool)
        # centred padding; offset is added to the centres
        self.offset = np.where(ok[:, None], (np.array(self.out_shape) - shapes) // 2, 0)

    def read(self, hdu, dtype) -> np.ndarray:
        n = len(self.starts)
        idx = np.flatnonzero(self.ok & ~self.failed)
        if idx.size == 0:
            return np.zeros((n,) + self.out_shape, dtype=dtype)
        sizes = self.shapes[:, 0] * self.shapes[:, 1]
        lo = int(self.starts[idx].min())
        hi = int((self.starts[idx] + sizes[idx]).max())
        flat = None
        if hi - lo <= _GAP_FACTOR * sizes[idx].sum():
            try:
                flat = np.asarray(hdu[lo:hi])
            except OSError:  # e.g. a corrupt compressed tile: find the stamps it hits
                flat = None
        if flat is not None and self._packed(idx, sizes, lo):
            # the usual file: equal stamps back to back, nothing to pad; one reshape, and
            # a copy only to convert the type
            return flat.reshape((n,) + self.out_shape).astype(dtype, copy=False)
        out = np.zeros((n,) + self.out_shape, dtype=dtype)
        errors = []
        for i in idx:
            s, size = int(self.starts[i]), int(sizes[i])
            try:
                pix = flat[s - lo : s - lo + size] if flat is not None else np.asarray(
                    hdu[s : s + size])
            except OSError as err:
                self.failed[i] = True
                errors.append(err)
                continue
            ny, nx = self.shapes[i]
            oy, ox = self.offset[i]
            out[i, oy : oy + ny, ox : ox + nx] = pix.reshape(ny, nx)
        if len(errors) == idx.size:  # nothing readable: the file, not an object, is bad
            raise MEDSError(f"{self.path}: cannot read {hdu.get_extname()}: "
                            f"{_one_line(errors[0])}")
        return out


    def _packed(self, idx: np.ndarray, sizes: np.ndarray, lo: int) -> bool:
        """Every stamp is read, of the output shape, and they lie back to back from ``lo``."""
        n = len(self.starts)
        if idx.size != n or not np.all(self.shapes == self.out_shape):
            return False
        size = int(sizes[0])
        return bool(np.array_equal(self.starts, lo + size * np.arange(n)))


def _inside(start: np.ndarray, size: np.ndarray, naxis: int) -> np.ndarray:
    """Stamps ``[start, start + size)`` that lie within ``[0, naxis)``."""
    return (start >= 0) & (size > 0) & (start < naxis) & (size <= naxis - start)


@dataclass(frozen=True)
class _FileInfo:
    """What validation learned about a file; small, so the reader pickles cheaply."""

    n: int
    extensions: frozenset
    columns: frozenset
    psf_shape: tuple[str, str]  # the PSF size columns (psf_row_size/col or psf_box_size)
    width: int  # cutout slots per object
    image_naxis: int
    psf_naxis: int
    bad_image: np.ndarray  # sorted keys object * width + slot of stamps not to be read
    bad_psf: np.ndarray
    fallback_box: int  # stamp shape for a range without one readable stamp
    fallback_psf: tuple[int, int]
    checked: bool = True  # layout checked (False: headers only, bad_* not known yet)

    @property
    def read_columns(self) -> list[str]:
        """The ``object_data`` columns :meth:`MEDSFile.read_batch` reads."""
        cols = list(L.REQUIRED_COLUMNS) + list(dict.fromkeys(self.psf_shape))
        return cols + [c for c in L.PSF_CENTRE_COLUMNS if c in self.columns]


class _Geometry:
    """Integer layout columns of ``object_data`` rows as ``(n, width)`` arrays.

    Sizes of stamps that cannot exist (non-positive, larger than the array) are -1,
    so garbage never overflows or allocates.
    """

    def __init__(self, od: np.ndarray, n: int, info: _FileInfo):
        self.od, self.n, self.width = od, n, info.width
        self.ncut = L.as_index(od["ncutout"])
        self.box = L.as_index(od["box_size"])
        self.start = L.as_index(L.slots(od["start_row"], n, info.width))
        self.psf_start = L.as_index(L.slots(od["psf_start_row"], n, info.width))
        rows_col, cols_col = info.psf_shape
        self.psf_rows = L.as_index(L.slots(od[rows_col], n, info.width))
        self.psf_cols = L.as_index(L.slots(od[cols_col], n, info.width))
        side_ok = (self.box > 0) & (self.box <= np.sqrt(info.image_naxis))
        size = np.where(side_ok, np.where(side_ok, self.box, 0) ** 2, -1)
        self.image_size = np.broadcast_to(size[:, None], (n, info.width))
        self.psf_size = _rect_size(self.psf_rows, self.psf_cols, info.psf_naxis)
        self.has_psf_centre = all(c in od.dtype.names for c in L.PSF_CENTRE_COLUMNS)

    def float_column(self, name: str, c: int) -> np.ndarray:
        """Cutout ``c`` of a float column as float64 (shape ``(n,)``)."""
        return np.asarray(L.slots(self.od[name], self.n, self.width)[:, c], dtype=np.float64)

    def psf_centre(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """PSF centre of cutout ``c``: stored, or the stamp centre as the reference reader."""
        if self.has_psf_centre:
            return tuple(self.float_column(name, c) for name in L.PSF_CENTRE_COLUMNS)
        return (self.psf_rows[:, c] - 1) / 2.0, (self.psf_cols[:, c] - 1) / 2.0


def _rect_size(rows: np.ndarray, cols: np.ndarray, naxis: int) -> np.ndarray:
    """``rows * cols`` where both are positive and the product fits in ``naxis``, else -1."""
    ok = (rows > 0) & (cols > 0) & (rows <= naxis) & (cols <= naxis)
    ok &= np.where(ok, cols, 1) <= naxis // np.where(ok, rows, 1)
    return np.where(ok, np.where(ok, rows, 0) * np.where(ok, cols, 0), -1)


# ------------------------------------------------------------------- validation
def _one_line(err: BaseException) -> str:
    """An exception as one line (cfitsio messages span several)."""
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


@contextmanager
def _reading(path: str, what: str):
    """Turn any failure of the FITS library while reading ``what`` into a MEDSError."""
    try:
        yield
    except MEDSError:
        raise
    except Exception as err:  # fitsio raises OSError, ValueError, UnicodeDecodeError...
        raise MEDSError(f"{path}: cannot read {what}: {_one_line(err)}") from err


def _validate(path: str, layout: bool = True) -> _FileInfo:
    """Check the file's headers and (``layout``) its geometry; what :class:`MEDSFile`
    keeps."""
    if not os.path.exists(path):
        raise InputNotFoundError(f"MEDS file not found: {path}")
    if os.path.isdir(path):
        raise MEDSError(f"{path}: is a directory, not a MEDS FITS file")
    with open(path, "rb") as fh:
        head = fh.read(80)
    if not head.startswith(b"SIMPLE  ="):
        raise MEDSError(f"{path}: not a FITS file (no SIMPLE card at the start)")
    size = os.path.getsize(path)
    truncated = size % _FITS_BLOCK != 0
    try:
        f = fitsio.FITS(path)
    except Exception as err:  # OSError, or UnicodeDecodeError for garbage in a header
        hint = "truncated or corrupt" if truncated else "unreadable"
        raise MEDSError(f"{path}: FITS file is {hint}: {_one_line(err)}") from err
    with f:
        with _reading(path, "the FITS headers"):
            hdus = list(f)
            names = [h.get_extname().lower() for h in hdus]
            data_end = max(h.get_offsets()["data_end"] for h in hdus)
        if truncated or data_end > size:
            raise MEDSError(
                f"{path}: FITS file is truncated ({size} bytes, not a whole number of "
                f"{_FITS_BLOCK}-byte blocks or shorter than its last HDU)"
            )
        missing = [e for e in L.REQUIRED_EXTENSIONS if e not in names]
        if missing:
            raise MEDSError(f"{path}: not a usable MEDS file: missing extension(s) {missing}")
        extensions = frozenset(names)
        naxis = {}
        for ext in L.CUTOUT_EXTENSIONS + (L.PSF,):
            if ext in extensions:
                with _reading(path, f"the {ext} header"):
                    dims = f[ext].get_dims()
                if len(dims) != 1 or dims[0] < 1:
                    raise MEDSError(f"{path}: {ext} must be a flat 1-d pixel array, "
                                    f"got dimensions {list(dims)}")
                naxis[ext] = int(dims[0])
        with _reading(path, "the object_data header"):
            hdu = f[L.OBJECT_DATA]
            columns = frozenset(hdu.get_colnames())
            n = int(hdu.get_nrows())
            dtype = hdu.get_rec_dtype()[0]
        if n < 1:
            raise MEDSError(f"{path}: object_data has no rows: no objects to measure")
        psf_shape = _check_columns(path, columns, dtype)

    cut_naxis = {e: v for e, v in naxis.items() if e != L.PSF}
    if len(set(cut_naxis.values())) > 1:
        raise MEDSError(f"{path}: cutout extensions differ in length ({cut_naxis} pixels); "
                        "they must share one start_row/box_size layout")
    info = _FileInfo(
        n=n, extensions=extensions, columns=columns, psf_shape=psf_shape,
        width=int(np.prod(dtype["start_row"].shape, dtype=np.int64)),
        image_naxis=naxis[L.IMAGE], psf_naxis=naxis[L.PSF], bad_image=np.zeros(0, np.int64),
        bad_psf=np.zeros(0, np.int64), fallback_box=MIN_STAMP,
        fallback_psf=(MIN_STAMP, MIN_STAMP), checked=False,
    )
    return _check_file_geometry(path, info) if layout else info


def _check_file_geometry(path: str, info: _FileInfo) -> _FileInfo:
    """Read the geometry columns of ``object_data`` and check them (:func:`_check_geometry`)."""
    wanted = list(dict.fromkeys(
        ["id", "ncutout", "box_size", "start_row", "psf_start_row", *info.psf_shape,
         *(c for row in L.JACOBIAN_COLUMNS for c in row)]))
    with _reading(path, "the object_data table"), fitsio.FITS(path) as f:
        od = f[L.OBJECT_DATA].read(columns=wanted)
    return _check_geometry(path, od, replace(info, checked=True))


def _check_columns(path: str, columns, dtype: np.dtype) -> tuple[str, str]:
    """Required columns present and numeric; returns the PSF size columns."""
    lacking = [c for c in L.REQUIRED_COLUMNS if c not in columns]
    psf_shape = L.psf_shape_columns(columns)
    if psf_shape is None:
        lacking.append(f"{L.PSF_SHAPE_COLUMNS[0]} and {L.PSF_SHAPE_COLUMNS[1]}, or "
                       f"{L.PSF_BOX_SIZE}")
    if lacking:
        raise MEDSError(f"{path}: object_data lacks required column(s) {lacking}")
    numeric = [*L.REQUIRED_COLUMNS, *psf_shape, *L.PSF_CENTRE_COLUMNS, "ra", "dec", "patch"]
    for name in dict.fromkeys(numeric):
        if name not in columns:
            continue
        kind = dtype[name].base.kind
        if kind not in "iuf" or (name == "id" and kind not in "iu"):
            want = "an integer" if name == "id" else "a number"
            raise MEDSError(f"{path}: object_data column {name} holds {dtype[name].base} "
                            f"values; expected {want}")
    return psf_shape


def _check_geometry(path: str, od: np.ndarray, info: _FileInfo) -> _FileInfo:
    """Layout and Jacobians of every used cutout slot; refuse systematic disagreement."""
    n, width = info.n, info.width
    with _reading(path, "the object_data table"):
        geo = _Geometry(od, n, info)
    used = np.arange(width)[None, :] < geo.ncut[:, None]
    obj = np.broadcast_to(np.arange(n)[:, None], used.shape)[used]
    slot = np.broadcast_to(np.arange(width)[None, :], used.shape)[used]
    n_used = int(np.count_nonzero(used.any(axis=1)))
    ids = np.asarray(od["id"])
    shape_cols = info.psf_shape

    keys = np.arange(n * width, dtype=np.int64).reshape(n, width)  # the order writers use

    def layout(ext, start, size, naxis, start_col, size_txt, sides, square):
        starts = start[used]
        code = L.check_layout(starts, size[used], naxis, key=keys[used], anchors=start[~used],
                              anchor_key=keys[~used], anchor_size=size[~used],
                              sides=sides[used], square=square)
        bad = code != L.LAYOUT_OK
        left = np.flatnonzero(code == L.PIXELS_LEFT)
        if left.size:
            end = int(starts[left[0]] + size[used][left[0]])
            raise MEDSError(
                f"{path}: {ext} holds {naxis} pixels but the last stamp object_data describes "
                f"ends at {end}: {naxis - end} pixels, room for whole stamps, belong to no "
                f"object (object_data lacks rows, or {start_col} is wrong)"
            )
        bad_objects = np.unique(obj[bad])
        if 2 * len(bad_objects) > n_used:
            k = np.flatnonzero(bad)[0]
            i, j = int(obj[k]), int(slot[k])
            detail = _misfit(code[k], starts, int(starts[k]), int(size[used][k]), naxis,
                             start_col, size_txt(i, j), ext)
            where = f"object {i} (id {ids[i]})" + (f", cutout {j}" if width > 1 else "")
            raise MEDSError(
                f"{path}: {ext} layout disagrees with object_data for {len(bad_objects)} of "
                f"{n_used} objects, e.g. {where}: {detail}; refusing the file rather than "
                "measuring misplaced pixels"
            )
        return np.sort(keys[used][bad])

    box = np.broadcast_to(geo.box[:, None, None], (n, width, 2))
    bad_image = layout(L.IMAGE, geo.start, geo.image_size, info.image_naxis, "start_row",
                       lambda i, j: f"box_size {geo.box[i]}", box, True)
    if shape_cols[0] == shape_cols[1]:
        def psf_txt(i, j):
            return f"{shape_cols[0]} {geo.psf_rows[i, j]}"
    else:
        def psf_txt(i, j):
            return (f"{shape_cols[0]} x {shape_cols[1]} = {geo.psf_rows[i, j]} x "
                    f"{geo.psf_cols[i, j]}")
    bad_psf = layout(L.PSF, geo.psf_start, geo.psf_size, info.psf_naxis, "psf_start_row",
                     psf_txt, np.stack([geo.psf_rows, geo.psf_cols], axis=-1),
                     shape_cols[0] == shape_cols[1])

    jac = np.empty(used.shape + (2, 2))
    with _reading(path, "the object_data table"):
        for (a, b), name in np.ndenumerate(np.array(L.JACOBIAN_COLUMNS)):
            jac[..., a, b] = L.slots(od[name], n, width)
    bad_jac = bad_jacobians(jac[used])
    if 2 * np.count_nonzero(bad_jac) > np.count_nonzero(used):
        k = np.flatnonzero(bad_jac)[0]
        i = int(obj[k])
        raise MEDSError(
            f"{path}: the Jacobian (dudrow, dudcol, dvdrow, dvdcol) is non-finite, singular "
            f"or of absurd scale for {np.count_nonzero(bad_jac)} of {np.count_nonzero(used)} "
            f"cutouts, e.g. object {i} (id {ids[i]}): {jac[used][k].tolist()}; expected "
            "arcsec per pixel, [[0, 0.263], [0.263, 0]] for a plain DECam pixel"
        )

    # the stamp shape of a range without any readable stamp: the first good one's
    good = used[:, 0] & ~np.isin(np.arange(n) * width, bad_image)
    first = int(np.argmax(good)) if good.any() else None
    fallback_box = int(geo.box[first]) if first is not None else MIN_STAMP
    good = used[:, 0] & ~np.isin(np.arange(n) * width, bad_psf)
    first = int(np.argmax(good)) if good.any() else None
    fallback_psf = ((int(geo.psf_rows[first, 0]), int(geo.psf_cols[first, 0]))
                    if first is not None else (MIN_STAMP, MIN_STAMP))
    return replace(info, bad_image=bad_image, bad_psf=bad_psf, fallback_box=fallback_box,
                   fallback_psf=fallback_psf)


def _misfit(code: int, starts: np.ndarray, start: int, size: int, naxis: int, start_col: str,
            size_txt: str, ext: str) -> str:
    """What is wrong with one stamp, and what the stored layout expects instead."""
    if code == L.START_OUTSIDE:
        return f"{start_col} {start} lies outside the {naxis} pixels of {ext}"
    if code == L.SIZE_OUTSIDE:
        if size <= 0:
            return f"{size_txt} is not a usable stamp size"
        return (f"{size_txt} gives {size} pixels from {start_col} {start}, past the end of "
                f"{ext} ({naxis} pixels)")
    later = starts[starts > start]
    stride = (int(later.min()) if later.size else naxis) - start
    side = int(round(stride**0.5))
    shape = f" ({side}x{side})" if side * side == stride else ""
    if code == L.SIZE_MISFIT:
        return (f"{size_txt} gives {size} pixels but the stored stamp is {stride} pixels"
                f"{shape} (to the next {start_col}); stamps are stored back to back")
    return (f"{start_col} {start} is not where a stored stamp begins (expected 0 or the end "
            "of another stamp; stamps are stored back to back)")
