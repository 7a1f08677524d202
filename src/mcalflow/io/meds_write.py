"""Write DES-style MEDS files, all at once or incrementally in object chunks.

Layout (one cutout per object, cutout 0 = the coadd): extensions ``object_data``,
``image_info`` (one row, the coadd), ``metadata`` (one row), flat 1-D
``image_cutouts``, ``weight_cutouts``, ``seg_cutouts`` (i4), ``bmask_cutouts`` (i4),
optional ``noise_cutouts`` and ``psf``. Object ``i`` occupies pixels
``i * box_size**2`` onwards of every cutout extension and ``i * py * px`` onwards of
``psf``. Pixels default to float64 (``pixel_dtype="f8"``) so that write/read round
trips are bit-exact; DES itself uses float32, pass ``pixel_dtype="f4"`` to save space.

Files are written to a temporary name in the destination directory and renamed only
when every object has been written, so a crashed simulation never leaves a
plausible-looking partial MEDS behind.
"""

from __future__ import annotations

import os
import secrets
from importlib.metadata import PackageNotFoundError, version
from types import TracebackType

import fitsio
import numpy as np

from mcalflow.errors import MEDSError
from mcalflow.io import meds_layout as L
from mcalflow.stamps import StampBatch

_INIT_BLOCK = 100_000  # object_data rows pre-filled per fitsio call (bounds memory)


class MEDSWriter:
    """Context manager writing a MEDS file chunk by chunk.

    Parameters
    ----------
    path : str or os.PathLike
        Destination file.
    n_objects : int
        Total number of objects the file will hold.
    box_size : int
        Side of the square image stamps.
    psf_shape : (int, int)
        ``(py, px)`` of the PSF stamps (need not be square or match ``box_size``).
    has_noise : bool
        Write ``noise_cutouts``; every batch must then carry ``noise``.
    has_bmask : bool
        Every batch carries ``bmask``. ``bmask_cutouts`` is always written (DES readers
        expect it); without a bmask it is zero.
    has_patch : bool
        Add an i8 ``patch`` column to ``object_data``; batches must carry ``patch``.
    pixel_dtype : {"f8", "f4"}
        Storage type of image, weight, noise and PSF pixels.
    metadata : dict, optional
        Extra entries of the one-row ``metadata`` table (str, int, float values; other
        values are stored as their ``str``).
    image_info_extra : dict, optional
        Column values for the single ``image_info`` row; known DES columns are
        overridden, unknown ones added.
    overwrite : bool
        Replace an existing file instead of raising :class:`FileExistsError`.

    Examples
    --------
    >>> with MEDSWriter("sim.fits", 100_000, 48, (25, 25)) as w:   # doctest: +SKIP
    ...     for start in range(0, 100_000, 1000):
    ...         w.write(start, make_batch(start, 1000))
    """

    def __init__(
        self,
        path: str | os.PathLike,
        n_objects: int,
        box_size: int,
        psf_shape: tuple[int, int],
        has_noise: bool = False,
        has_bmask: bool = True,
        *,
        has_patch: bool = False,
        pixel_dtype: str = "f8",
        metadata: dict | None = None,
        image_info_extra: dict | None = None,
        overwrite: bool = False,
    ):
        self.path = os.fspath(path)
        self.n_objects = int(n_objects)
        self.box_size = int(box_size)
        self.psf_shape = (int(psf_shape[0]), int(psf_shape[1]))
        self.has_noise = bool(has_noise)
        self.has_bmask = bool(has_bmask)
        self.has_patch = bool(has_patch)
        self.pixel_dtype = np.dtype(pixel_dtype)
        if self.pixel_dtype not in (np.dtype("f8"), np.dtype("f4")):
            raise MEDSError(f"pixel_dtype must be 'f8' or 'f4', got {pixel_dtype!r}")
        if self.n_objects < 1 or self.box_size < 1 or min(self.psf_shape) < 1:
            raise MEDSError(
                f"{self.path}: need n_objects, box_size and psf_shape >= 1, got "
                f"{self.n_objects}, {self.box_size}, {self.psf_shape}"
            )
        self.metadata = dict(metadata or {})
        self.image_info_extra = dict(image_info_extra or {})
        self.overwrite = overwrite
        extra = [("patch", "i8")] if self.has_patch else []
        self._od_dtype = L.object_data_dtype(1, extra)
        self._fits: fitsio.FITS | None = None
        self._tmp: str | None = None
        self._written = np.zeros(self.n_objects, dtype=bool)

    # --------------------------------------------------------------- lifecycle
    def __enter__(self) -> MEDSWriter:
        self.open()
        return self

    def __exit__(self, exc_type, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def open(self) -> None:
        """Create the temporary file with every extension sized for ``n_objects``."""
        if os.path.exists(self.path) and not self.overwrite:
            raise FileExistsError(f"{self.path} exists; pass overwrite=True to replace it")
        directory, base = os.path.split(os.path.abspath(self.path))
        # cfitsio gives [ ] ! + special meanings in names: keep the temp name plain
        safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in base)
        self._tmp = os.path.join(directory, f".{safe}.tmp-{secrets.token_hex(4)}")
        self._fits = fitsio.FITS(self._tmp, "rw", clobber=True)
        f = self._fits
        for lo in range(0, self.n_objects, _INIT_BLOCK):
            rows = self._default_rows(lo, min(lo + _INIT_BLOCK, self.n_objects))
            if lo == 0:
                f.write(rows, extname=L.OBJECT_DATA)
            else:
                f[L.OBJECT_DATA].append(rows)
        f.write(self._image_info(), extname=L.IMAGE_INFO)
        f.write(self._metadata_table(), extname=L.METADATA)
        npix = self.n_objects * self.box_size**2
        for ext in self._pixel_extensions():
            dtype = "i4" if ext in (L.SEG, L.BMASK) else self.pixel_dtype.str.lstrip("<>=")
            f.create_image_hdu(dims=[npix], dtype=dtype, extname=ext)
        psf_npix = self.n_objects * self.psf_shape[0] * self.psf_shape[1]
        f.create_image_hdu(dims=[psf_npix], dtype=self.pixel_dtype.str.lstrip("<>="),
                           extname=L.PSF)

    def close(self) -> None:
        """Finish the file and move it into place; every object must have been written."""
        if self._fits is None:
            return
        missing = np.flatnonzero(~self._written)
        if missing.size:
            self.abort()
            raise MEDSError(
                f"{self.path}: {missing.size} of {self.n_objects} objects were never written "
                f"(first missing index {missing[0]}); file not created"
            )
        self._fits.close()
        self._fits = None
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Close and delete the temporary file without creating ``path``."""
        if self._fits is not None:
            self._fits.close()
            self._fits = None
        if self._tmp is not None and os.path.exists(self._tmp):
            os.remove(self._tmp)

    # ------------------------------------------------------------------- write
    def write(self, start: int, batch: StampBatch, seg: np.ndarray | None = None) -> None:
        """Write ``batch`` as objects ``start .. start + len(batch) - 1``.

        Parameters
        ----------
        start : int
            Index of the first object of the batch in the file.
        batch : StampBatch
            Square stamps of side ``box_size`` and PSFs of ``psf_shape``.
        seg : ndarray (N, box, box) of int, optional
            Segmentation maps; zero when omitted.
        """
        if self._fits is None:
            raise MEDSError(f"{self.path}: writer is not open (use it as a context manager)")
        n = len(batch)
        start = int(start)
        stop = start + n
        if start < 0 or stop > self.n_objects:
            raise MEDSError(
                f"{self.path}: objects [{start}, {stop}) outside [0, {self.n_objects})"
            )
        self._check_batch(batch, seg)
        f = self._fits
        f[L.OBJECT_DATA].write(self._rows(start, batch), firstrow=start)

        npix = self.box_size**2
        off = start * npix
        f[L.IMAGE].write(batch.image.astype(self.pixel_dtype).ravel(), start=off)
        f[L.WEIGHT].write(batch.weight.astype(self.pixel_dtype).ravel(), start=off)
        zeros = np.zeros(n * npix, dtype="i4")
        seg_flat = zeros if seg is None else np.asarray(seg, dtype="i4").ravel()
        f[L.SEG].write(seg_flat, start=off)
        bmask = zeros if batch.bmask is None else batch.bmask.astype("i4").ravel()
        f[L.BMASK].write(bmask, start=off)
        if self.has_noise:
            f[L.NOISE].write(batch.noise.astype(self.pixel_dtype).ravel(), start=off)
        psf_npix = self.psf_shape[0] * self.psf_shape[1]
        f[L.PSF].write(batch.psf.astype(self.pixel_dtype).ravel(), start=start * psf_npix)
        self._written[start:stop] = True

    # ---------------------------------------------------------------- helpers
    def _pixel_extensions(self) -> list[str]:
        exts = [L.IMAGE, L.WEIGHT, L.SEG, L.BMASK]
        return exts + [L.NOISE] if self.has_noise else exts

    def _check_batch(self, batch: StampBatch, seg) -> None:
        ny, nx = batch.stamp_shape
        if ny != nx:
            raise MEDSError(f"{self.path}: MEDS stamps must be square (box_size); got {ny}x{nx}")
        if ny != self.box_size:
            raise MEDSError(f"{self.path}: stamp size {ny} does not match box_size {self.box_size}")
        if batch.psf.shape[1:] != self.psf_shape:
            raise MEDSError(
                f"{self.path}: PSF shape {batch.psf.shape[1:]} does not match {self.psf_shape}"
            )
        for attr, wanted in (("noise", self.has_noise), ("bmask", self.has_bmask),
                             ("patch", self.has_patch)):
            present = getattr(batch, attr) is not None
            if present != wanted:
                raise MEDSError(
                    f"{self.path}: writer opened with has_{attr}={wanted} but the batch "
                    f"{'has' if present else 'has no'} {attr}"
                )
        if seg is not None and np.shape(seg) != batch.image.shape:
            raise MEDSError(f"{self.path}: seg shape {np.shape(seg)} != {batch.image.shape}")

    def _default_rows(self, lo: int, hi: int) -> np.ndarray:
        """object_data rows that depend only on the index (filled before any write)."""
        py, px = self.psf_shape
        idx = np.arange(lo, hi, dtype=np.int64)
        rows = np.zeros(hi - lo, dtype=self._od_dtype)
        rows["id"] = -1
        rows["number"] = idx + 1  # DES: 1-based SExtractor number
        rows["box_size"] = self.box_size
        rows["ncutout"] = 1
        rows["start_row"][:, 0] = idx * self.box_size**2
        rows["psf_box_size"][:, 0] = max(py, px)
        rows["psf_row_size"][:, 0] = py
        rows["psf_col_size"][:, 0] = px
        rows["psf_start_row"][:, 0] = idx * py * px
        rows["ra"] = np.nan
        rows["dec"] = np.nan
        return rows

    def _rows(self, start: int, batch: StampBatch) -> np.ndarray:
        rows = self._default_rows(start, start + len(batch))
        rows["id"] = batch.ids
        # each stamp is its own "original image": orig = cutout coordinates
        for col, value in (
            ("cutout_row", batch.row0), ("cutout_col", batch.col0),
            ("orig_row", batch.row0), ("orig_col", batch.col0),
            ("dudrow", batch.jacobian[:, 0, 0]), ("dudcol", batch.jacobian[:, 0, 1]),
            ("dvdrow", batch.jacobian[:, 1, 0]), ("dvdcol", batch.jacobian[:, 1, 1]),
            ("psf_cutout_row", batch.psf_row0), ("psf_cutout_col", batch.psf_col0),
        ):
            rows[col][:, 0] = value
        if batch.ra is not None:
            rows["ra"] = batch.ra
        if batch.dec is not None:
            rows["dec"] = batch.dec
        if self.has_patch:
            rows["patch"] = batch.patch
        return rows

    def _image_info(self) -> np.ndarray:
        known = L.image_info_dtype().names
        extra = [(k, _scalar_dtype(v)) for k, v in self.image_info_extra.items() if k not in known]
        info = np.zeros(1, dtype=L.image_info_dtype(extra))
        base = os.path.basename(self.path)
        for key in ("image", "weight", "seg", "bmask"):
            info[f"{key}_path"] = base
        info["image_ext"], info["weight_ext"] = 4, 5  # 0-based HDU numbers in this file
        info["seg_ext"], info["bmask_ext"] = 6, 7
        info["bkg_path"] = ""
        info["bkg_ext"] = -1
        info["magzp"] = 30.0
        info["scale"] = 1.0
        info["position_offset"] = 1.0  # DES: FITS WCS is 1-based, cutout rows 0-based
        for key, value in self.image_info_extra.items():
            info[key] = value
        return info

    def _metadata_table(self) -> np.ndarray:
        entries = {
            "magzp_ref": 30.0,
            "DESDATA": "",
            "cutout_file": os.path.basename(self.path),
            "medsconf": "mcalflow",
            "mcalflow_version": _version(),
        }
        entries.update(self.metadata)
        values = {k: (v if isinstance(v, str | bool | int | float) else str(v))
                  for k, v in entries.items()}
        table = np.zeros(1, dtype=[(k, _scalar_dtype(v)) for k, v in values.items()])
        for key, value in values.items():
            table[key] = value
        return table


def _version() -> str:
    try:
        return version("mcalflow")
    except PackageNotFoundError:  # running from a source tree
        return "unknown"


def _scalar_dtype(value) -> str:
    """FITS-friendly numpy dtype for one metadata value."""
    if isinstance(value, bool | np.bool_):
        return "i2"
    if isinstance(value, int | np.integer):
        return "i8"
    if isinstance(value, float | np.floating):
        return "f8"
    return f"S{max(len(str(value).encode()), 1)}"


def write_meds(
    path: str | os.PathLike,
    batch: StampBatch,
    *,
    seg: np.ndarray | None = None,
    metadata: dict | None = None,
    image_info_extra: dict | None = None,
    overwrite: bool = False,
    pixel_dtype: str = "f8",
) -> None:
    """Write one StampBatch as a DES-style MEDS file (one cutout per object).

    Parameters
    ----------
    path : str or os.PathLike
        Destination file.
    batch : StampBatch
        Square image stamps; PSF stamps may have any size.
    seg : ndarray (N, box, box) of int, optional
        Segmentation maps (zero when omitted).
    metadata, image_info_extra, overwrite, pixel_dtype
        As for :class:`MEDSWriter`.

    Raises
    ------
    MEDSError
        For non-square stamps or inconsistent inputs.
    """
    ny, nx = batch.stamp_shape
    if ny != nx:
        raise MEDSError(f"{os.fspath(path)}: MEDS stamps must be square (box_size); "
                        f"got {ny}x{nx}")
    with MEDSWriter(
        path, len(batch), ny, batch.psf.shape[1:],
        has_noise=batch.noise is not None, has_bmask=batch.bmask is not None,
        has_patch=batch.patch is not None, pixel_dtype=pixel_dtype, metadata=metadata,
        image_info_extra=image_info_extra, overwrite=overwrite,
    ) as writer:
        writer.write(0, batch, seg=seg)
