"""Lazy, picklable reader of DES-style MEDS files.

A :class:`MEDSFile` stores only the path and a few validated facts; every
:meth:`MEDSFile.read_batch` opens its own ``fitsio.FITS`` handle (handles cannot be
pickled, so Dask tasks must open their own) and reads only the rows and pixel ranges
it needs.
"""

from __future__ import annotations

import os

import fitsio
import numpy as np

from mcalflow.io import meds_layout as L
from mcalflow.io.assemble import batch_from_stored
from mcalflow.io.errors import MEDSError
from mcalflow.io.protocol import check_range, input_stem
from mcalflow.stamps import StampBatch, pixel_jacobian

_FITS_BLOCK = 2880
_GAP_FACTOR = 2.0  # read one contiguous span if it is at most this much larger than needed


class MEDSFile:
    """A MEDS file opened lazily and validated on construction.

    Parameters
    ----------
    path : str or os.PathLike
        The MEDS file.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    MEDSError
        If it is not FITS, is truncated, or lacks ``object_data``, the cutout
        extensions, ``psf`` or a required ``object_data`` column.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._n, self._extensions, self._columns = _validate(self.path)
        self._metadata: dict | None = None

    @property
    def name(self) -> str:
        """File name without directory and ``.fits`` suffix."""
        return input_stem(self.path)

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"MEDSFile({self.path!r}, n={self._n})"

    @property
    def has_noise(self) -> bool:
        """Whether the file has ``noise_cutouts``."""
        return L.NOISE in self._extensions

    @property
    def metadata(self) -> dict:
        """The one-row ``metadata`` table as ``{column: python scalar}`` (empty if absent)."""
        if self._metadata is None:
            self._metadata = {}
            if L.METADATA in self._extensions:
                with fitsio.FITS(self.path) as f:
                    row = f[L.METADATA].read()
                if len(row):
                    for key in row.dtype.names:
                        value = row[key][0]
                        if isinstance(value, bytes):
                            value = value.decode().rstrip()
                        elif isinstance(value, np.generic):
                            value = value.item()
                        self._metadata[key] = value
        return dict(self._metadata)

    def positions(self) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
        """``(ra, dec, has_patch)`` of every object (NaN/None where absent); cheap."""
        cols = [c for c in ("ra", "dec") if c in self._columns]
        ra = dec = None
        if len(cols) == 2:
            with fitsio.FITS(self.path) as f:
                od = f[L.OBJECT_DATA].read(columns=cols)
            ra, dec = od["ra"].astype(np.float64), od["dec"].astype(np.float64)
        return ra, dec, "patch" in self._columns

    def read_batch(self, start: int, stop: int, cutout: int = 0) -> StampBatch:
        """Objects ``start <= i < stop``, cutout ``cutout`` of each, as a StampBatch.

        Objects with ``ncutout <= cutout`` are kept as rows with zero weight (flagged
        ``NO_GOOD_PIXELS`` by StampBatch). Stamps of different ``box_size`` (or PSF
        sizes) within the range are zero-padded, centred, to the largest one with
        zero weight in the padding and centres shifted to match.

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
        start, stop = check_range(start, stop, self._n, self.path)
        if cutout < 0:
            raise IndexError(f"{self.path}: cutout index must be >= 0, got {cutout}")
        n = stop - start
        cols = list(L.REQUIRED_COLUMNS) + [c for c in ("ra", "dec", "patch") if c in self._columns]
        with fitsio.FITS(self.path) as f:
            od = f[L.OBJECT_DATA].read(columns=cols, rows=np.arange(start, stop))

            def col(name):
                return L.per_cutout(od[name], n)

            ncut = np.asarray(od["ncutout"], dtype=np.int64)
            width = col("start_row").shape[1]
            ok = (ncut > cutout) & (cutout < width)
            c = min(cutout, width - 1)

            box = np.asarray(od["box_size"], dtype=np.int64)
            bmax = int(box[ok].max()) if ok.any() else int(box.max())
            starts = col("start_row")[:, c].astype(np.int64)
            img_shapes = np.stack([box, box], axis=1)
            reader = _StampReader(starts, img_shapes, ok, (bmax, bmax))
            image = reader.read(f[L.IMAGE], np.float64)
            weight = reader.read(f[L.WEIGHT], np.float64)
            bmask = reader.read(f[L.BMASK], np.int32) if L.BMASK in self._extensions else None
            noise = reader.read(f[L.NOISE], np.float64) if self.has_noise else None

            psf_shapes = np.stack([col("psf_row_size")[:, c], col("psf_col_size")[:, c]], axis=1)
            psf_shapes = psf_shapes.astype(np.int64)
            pmax = tuple(int(v) for v in (psf_shapes[ok] if ok.any() else psf_shapes).max(0))
            preader = _StampReader(col("psf_start_row")[:, c].astype(np.int64), psf_shapes, ok,
                                   pmax)
            psf = preader.read(f[L.PSF], np.float64)

        jac = np.empty((n, 2, 2))
        for (i, j), name in np.ndenumerate(np.array([["dudrow", "dudcol"], ["dvdrow", "dvdcol"]])):
            jac[:, i, j] = col(name)[:, c]
        # missing cutouts have junk geometry: give them a harmless one, zero weight flags them
        jac[~ok] = pixel_jacobian()
        row0 = np.where(ok, col("cutout_row")[:, c] + reader.offset[:, 0], (bmax - 1) / 2)
        col0 = np.where(ok, col("cutout_col")[:, c] + reader.offset[:, 1], (bmax - 1) / 2)
        prow0 = np.where(ok, col("psf_cutout_row")[:, c] + preader.offset[:, 0], (pmax[0] - 1) / 2)
        pcol0 = np.where(ok, col("psf_cutout_col")[:, c] + preader.offset[:, 1], (pmax[1] - 1) / 2)

        return batch_from_stored(
            image, weight, psf, jacobian=jac, row0=row0, col0=col0, psf_row0=prow0,
            psf_col0=pcol0, bmask=bmask, ids=np.asarray(od["id"], dtype=np.int64), noise=noise,
            ra=od["ra"] if "ra" in cols else None, dec=od["dec"] if "dec" in cols else None,
            patch=od["patch"] if "patch" in cols else None,
        )


class _StampReader:
    """Read stamps at given flat offsets, padding each to a common shape.

    Reads one contiguous span of the flat array when the wanted pixels fill most of
    it (the usual case: consecutive objects), otherwise one read per stamp.
    """

    def __init__(self, starts: np.ndarray, shapes: np.ndarray, ok: np.ndarray, out_shape):
        self.starts, self.shapes, self.ok = starts, shapes, ok
        self.out_shape = tuple(int(v) for v in out_shape)
        # centred padding; offset is added to the centres
        self.offset = np.where(ok[:, None], (np.array(self.out_shape) - shapes) // 2, 0)

    def read(self, hdu, dtype) -> np.ndarray:
        n = len(self.starts)
        out = np.zeros((n,) + self.out_shape, dtype=dtype)
        idx = np.flatnonzero(self.ok)
        if idx.size == 0:
            return out
        sizes = self.shapes[:, 0] * self.shapes[:, 1]
        lo = int(self.starts[idx].min())
        hi = int((self.starts[idx] + sizes[idx]).max())
        span = hi - lo <= _GAP_FACTOR * sizes[idx].sum()
        flat = np.asarray(hdu[lo:hi]) if span else None
        for i in idx:
            s, size = int(self.starts[i]), int(sizes[i])
            pix = flat[s - lo : s - lo + size] if span else np.asarray(hdu[s : s + size])
            ny, nx = self.shapes[i]
            oy, ox = self.offset[i]
            out[i, oy : oy + ny, ox : ox + nx] = pix.reshape(ny, nx)
        return out


def _validate(path: str) -> tuple[int, set[str], set[str]]:
    """Check the file and return ``(n_objects, extension names, object_data columns)``."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"MEDS file not found: {path}")
    if os.path.isdir(path):
        raise MEDSError(f"{path}: is a directory, not a MEDS FITS file")
    with open(path, "rb") as fh:
        head = fh.read(80)
    if not head.startswith(b"SIMPLE  ="):
        raise MEDSError(f"{path}: not a FITS file (no SIMPLE card at the start)")
    size = os.path.getsize(path)
    truncated = size % _FITS_BLOCK != 0
    try:
        with fitsio.FITS(path) as f:
            extensions = {h.get_extname().lower() for h in f}
            data_end = max(h.get_offsets()["data_end"] for h in f)
            missing = [e for e in L.REQUIRED_EXTENSIONS if e not in extensions]
            if not missing:
                columns = set(f[L.OBJECT_DATA].get_colnames())
                n = f[L.OBJECT_DATA].get_nrows()
    except OSError as err:
        hint = "truncated or corrupt" if truncated else "unreadable"
        raise MEDSError(f"{path}: FITS file is {hint}: {err}") from err
    if truncated or data_end > size:
        raise MEDSError(
            f"{path}: FITS file is truncated ({size} bytes, not a whole number of "
            f"{_FITS_BLOCK}-byte blocks or shorter than its last HDU)"
        )
    if missing:
        raise MEDSError(f"{path}: not a usable MEDS file: missing extension(s) {missing}")
    lacking = [c for c in L.REQUIRED_COLUMNS if c not in columns]
    if lacking:
        raise MEDSError(f"{path}: object_data lacks required column(s) {lacking}")
    return int(n), extensions, columns
