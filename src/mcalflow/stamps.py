"""StampBatch: the stacked image cutouts that flow through every step.

Batches, not single stamps, travel through Dask so engines and estimators vectorise
over objects. A StampBatch is validated once on construction: structural problems
(shapes, dtypes) raise :class:`StampError`; per-object problems (NaN pixels, zero
weights, a bad PSF, a centre outside the stamp, a singular Jacobian) are recorded in
``input_flags`` so the object still gets its (flagged) catalog row. ``strict=True``
turns those into errors that name the bad objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mcalflow import flags as F
from mcalflow.errors import StampError

DEFAULT_PIXEL_SCALE = 0.263  # arcsec / pixel (DECam)
#: smallest stamp side the engines handle (readers pad smaller stamps to it)
MIN_STAMP = 4
#: |det J| below this fraction of ``sum(J**2) / 2`` is singular: 1 for a square pixel, and
#: 1e-6 means one pixel axis a million times shorter than the other
SINGULAR_JACOBIAN = 1e-6
#: a PSF whose sum is this close to 1 is taken as already normalised (kept bit for bit)
PSF_UNIT_TOL = 1e-12
#: pixel scales ``sqrt|det J|`` (arcsec) beyond any instrument, whatever the angle unit: garbage
PIXEL_SCALE_RANGE = (1e-8, 1e8)


def pixel_jacobian(scale: float = DEFAULT_PIXEL_SCALE) -> np.ndarray:
    """The Jacobian of a plain pixel scale: u along columns, v along rows.

    In the MEDS order ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` that is
    ``[[0, scale], [scale, 0]]`` (ngmix ``DiagonalJacobian``, GalSim ``PixelScale``).
    """
    return np.array([[0.0, scale], [scale, 0.0]])


def bad_jacobians(jacobian: np.ndarray) -> np.ndarray:
    """Which of the ``(..., 2, 2)`` Jacobians are non-finite, singular or of absurd scale.

    Parameters
    ----------
    jacobian : ndarray (..., 2, 2)
        MEDS-order Jacobians.

    Returns
    -------
    ndarray of bool, shape ``jacobian.shape[:-2]``
    """
    j = np.asarray(jacobian, dtype=np.float64)
    with np.errstate(all="ignore"):  # garbage values overflow; they are what we look for
        det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
        norm2 = 0.5 * np.sum(j * j, axis=(-2, -1))
        lo, hi = PIXEL_SCALE_RANGE
        ok = np.all(np.isfinite(j), axis=(-2, -1)) & np.isfinite(det) & np.isfinite(norm2)
        ok &= np.abs(det) > SINGULAR_JACOBIAN * norm2
        ok &= (np.abs(det) >= lo * lo) & (np.abs(det) <= hi * hi)
    return ~ok


@dataclass(frozen=True, eq=False)
class StampBatch:
    """A batch of N image cutouts with their weights, PSFs and local WCS.

    Attributes
    ----------
    image, weight : ndarray (N, ny, nx) float64
        Pixel values and inverse-variance weights.
    psf : ndarray (N, py, px) float64
        PSF images (pixel response included), normalised to unit sum.
    jacobian : ndarray (N, 2, 2) float64
        ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` in arcsec / pixel.
    row0, col0 : ndarray (N,)
        Object centre in zero-based pixel coordinates of the stamp.
    psf_row0, psf_col0 : ndarray (N,)
        PSF centre in its stamp.
    bmask : ndarray (N, ny, nx) int32 or None
        Non-zero marks bad pixels (replaced before metacal).
    noise : ndarray (N, ny, nx) float64 or None
        A noise realisation per object (MEDS ``noise_cutouts``) used by fixnoise.
    ids : ndarray (N,) int64
    ra, dec : ndarray (N,) float64 or None
    patch : ndarray (N,) int64 or None
        Jackknife patch / group index.
    input_flags : ndarray (N,) int64
        Bits from :mod:`mcalflow.flags` found during validation.
    """

    image: np.ndarray
    weight: np.ndarray
    psf: np.ndarray
    jacobian: np.ndarray
    row0: np.ndarray
    col0: np.ndarray
    psf_row0: np.ndarray
    psf_col0: np.ndarray
    ids: np.ndarray
    bmask: np.ndarray | None = None
    noise: np.ndarray | None = None
    ra: np.ndarray | None = None
    dec: np.ndarray | None = None
    patch: np.ndarray | None = None
    input_flags: np.ndarray = field(default=None)  # type: ignore[assignment]

    # ------------------------------------------------------------------ build
    @classmethod
    def from_arrays(
        cls,
        image,
        weight,
        psf,
        jacobian=None,
        row0=None,
        col0=None,
        psf_row0=None,
        psf_col0=None,
        bmask=None,
        ids=None,
        noise=None,
        ra=None,
        dec=None,
        patch=None,
        flags=None,
        strict: bool = False,
    ) -> StampBatch:
        """Validate and stack arrays into a StampBatch.

        Parameters
        ----------
        image, weight : array_like (N, ny, nx)
            Images and inverse-variance weight maps. Non-finite pixels with weight flag
            the object ``BAD_IMAGE`` (the pixels are kept as given); non-finite or
            negative weights become 0 (``BAD_WEIGHT``).
        psf : array_like (N, py, px) or (py, px)
            PSF images; a single 2-D PSF is broadcast to all objects. Each is
            normalised to unit sum (objects with a non-positive sum are flagged).
        jacobian : array_like (N, 2, 2) or (2, 2), optional
            ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` in arcsec/pixel; default a
            0.263"/pixel scale, :func:`pixel_jacobian` (u along columns, v along rows).
            Non-finite, singular or absurd ones (:func:`bad_jacobians`) are flagged
            ``BAD_GEOMETRY`` and replaced by :func:`pixel_jacobian`.
        row0, col0, psf_row0, psf_col0 : array_like (N,), optional
            Centres in zero-based pixels; default ``(n - 1) / 2``. Centres outside the
            stamp are flagged ``CEN_OUTSIDE``; non-finite ones also become the centre.
        bmask : array_like (N, ny, nx) of int, optional
            Non-zero marks bad pixels.
        ids : array_like (N,) of int, optional
            Object ids (default ``0..N-1``); they seed fixnoise, so keep them unique.
        noise : array_like (N, ny, nx), optional
            Noise realisation per object for fixnoise.
        ra, dec : array_like (N,), optional
            Sky position in degrees.
        patch : array_like (N,) of int, optional
            Jackknife patch or group index.
        flags : array_like (N,) of int, optional
            Bits the caller already found (a reader's ``BAD_GEOMETRY`` for stamps it
            could not read), OR-ed into ``input_flags``.
        strict : bool
            Raise on per-object problems instead of flagging them.

        Returns
        -------
        StampBatch

        Raises
        ------
        StampError
            For wrong shapes, dtypes or (with ``strict``) bad objects.
        """
        image = _as_float_stack(image, "image")
        n, ny, nx = image.shape
        weight = _as_float_stack(weight, "weight", shape=image.shape)
        psf = np.asarray(psf)
        if psf.ndim == 2:
            psf = np.broadcast_to(psf, (n,) + psf.shape)
        psf = _as_float_stack(psf, "psf", nobj=n)
        _, py, px = psf.shape

        if jacobian is None:
            jacobian = pixel_jacobian()
        jacobian = np.asarray(jacobian, dtype=np.float64)
        if jacobian.shape == (2, 2):
            jacobian = np.broadcast_to(jacobian, (n, 2, 2))
        if jacobian.shape != (n, 2, 2):
            raise StampError("jacobian must have shape (N, 2, 2)", jacobian.shape, (n, 2, 2))
        jacobian = np.array(jacobian)  # a copy: bad entries are replaced below

        row0 = _vector(row0, n, (ny - 1) / 2.0, "row0")
        col0 = _vector(col0, n, (nx - 1) / 2.0, "col0")
        psf_row0 = _vector(psf_row0, n, (py - 1) / 2.0, "psf_row0")
        psf_col0 = _vector(psf_col0, n, (px - 1) / 2.0, "psf_col0")

        if ids is None:
            ids = np.arange(n, dtype=np.int64)
        ids = np.asarray(ids)
        if ids.shape != (n,) or not np.issubdtype(ids.dtype, np.integer):
            raise StampError("ids must be N integers", (ids.shape, str(ids.dtype)), (n,))
        ids = ids.astype(np.int64)

        if bmask is not None:
            bmask = np.asarray(bmask)
            if bmask.shape != image.shape:
                raise StampError("bmask shape must match image", bmask.shape, image.shape)
            if not np.issubdtype(bmask.dtype, np.integer) and bmask.dtype != bool:
                raise StampError("bmask must be integer", str(bmask.dtype), "int")
            bmask = np.ascontiguousarray(bmask, dtype=np.int32)
        if noise is not None:
            noise = _as_float_stack(noise, "noise", shape=image.shape)
        ra = None if ra is None else _vector(ra, n, 0.0, "ra")
        dec = None if dec is None else _vector(dec, n, 0.0, "dec")
        if patch is not None:
            patch = np.asarray(patch, dtype=np.int64).reshape(-1)
            if patch.shape != (n,):
                raise StampError("patch must have N entries", patch.shape, (n,))

        if flags is None:
            flags = np.zeros(n, dtype=np.int64)
        else:
            flags = np.asarray(flags)
            if flags.shape != (n,) or not np.issubdtype(flags.dtype, np.integer):
                raise StampError("flags must be N integers", (flags.shape, str(flags.dtype)),
                                 (n,))
            flags = flags.astype(np.int64)

        bad_jac = bad_jacobians(jacobian)
        if strict and bad_jac.any():
            raise StampError("jacobian must be finite, non-singular and of plausible scale: "
                             + ", ".join(f"id {i}" for i in ids[bad_jac]))
        flags[bad_jac] |= F.BAD_GEOMETRY
        # a harmless stand-in so PSF moments and kernels of the flagged object stay finite
        jacobian[bad_jac] = pixel_jacobian()

        # here, not at the top: the driver of a run imports this module without numba
        from mcalflow import stamps_nb as K

        bits = K.pixel_checks(image, weight)
        if (bits & K.BAD_WEIGHT).any():  # rare: only then a copy of the weights
            weight = weight.copy()
            with np.errstate(invalid="ignore"):
                weight[~(np.isfinite(weight) & (weight >= 0))] = 0.0
        for bit, flag in ((K.BAD_WEIGHT, F.BAD_WEIGHT), (K.BAD_IMAGE, F.BAD_IMAGE),
                          (K.NO_GOOD, F.NO_GOOD_PIXELS), (K.EMPTY, F.EMPTY_IMAGE)):
            flags[(bits & bit) != 0] |= flag
        if noise is not None:
            flags[~K.all_finite(noise)] |= F.BAD_NOISE

        psf_ok = K.all_finite(psf)
        with np.errstate(invalid="ignore", over="ignore"):  # the sums of bad PSFs are unused
            psf_sum = np.where(psf_ok, psf.sum(axis=(1, 2)), 0.0)
        psf_ok &= psf_sum > 0
        flags[~psf_ok] |= F.BAD_PSF
        # a PSF already at unit sum to rounding (as mcalflow writes them) is kept as
        # given: dividing by a sum of 1 +/- 1e-16 again would flip last bits, and a
        # write/read round trip would not be exact; a batch of such PSFs needs no pass
        unit = psf_ok & (np.abs(psf_sum - 1.0) < PSF_UNIT_TOL)
        if not unit.all():
            norm = np.where(psf_ok & ~unit, psf_sum, 1.0)[:, None, None]
            with np.errstate(invalid="ignore", over="ignore"):
                psf = np.where(psf_ok[:, None, None], psf / norm, 0.0)

        outside = np.zeros(n, dtype=bool)
        for cen, size in ((row0, ny), (col0, nx), (psf_row0, py), (psf_col0, px)):
            outside |= ~((cen >= -0.5) & (cen <= size - 0.5))  # NaN is outside too
            # non-finite centres of flagged objects become the stamp centre, for finite sums
            cen[~np.isfinite(cen)] = (size - 1) / 2.0
        flags[outside] |= F.CEN_OUTSIDE

        batch = cls(
            image=image, weight=weight, psf=np.ascontiguousarray(psf), jacobian=jacobian,
            row0=row0, col0=col0, psf_row0=psf_row0, psf_col0=psf_col0, ids=ids,
            bmask=bmask, noise=noise, ra=ra, dec=dec, patch=patch, input_flags=flags,
        )
        if strict and flags.any():
            raise StampError("bad objects in batch: " + batch.problems())
        return batch

    # ------------------------------------------------------------- accessors
    def __len__(self) -> int:
        return self.image.shape[0]

    @property
    def stamp_shape(self) -> tuple[int, int]:
        """(ny, nx) of the image stamps."""
        return self.image.shape[1:]

    def problems(self) -> str:
        """Human-readable list of flagged objects: ``"id 3: BAD_IMAGE; id 7: BAD_PSF"``."""
        bad = np.flatnonzero(self.input_flags)
        return "; ".join(f"id {self.ids[i]}: {F.flagstr(self.input_flags[i])}" for i in bad)

    def subset(self, index) -> StampBatch:
        """A new batch with the objects selected by ``index`` (slice, mask or indices)."""
        kw = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            kw[name] = None if value is None else np.ascontiguousarray(value[index])
        return StampBatch(**kw)

    def with_arrays(self, **arrays) -> StampBatch:
        """A copy with some arrays replaced (no re-validation)."""
        return replace(self, **arrays)

    @staticmethod
    def concat(batches: list[StampBatch]) -> StampBatch:
        """Stack batches with identical stamp shapes into one."""
        kw = {}
        for name in StampBatch.__dataclass_fields__:
            values = [getattr(b, name) for b in batches]
            if any(v is None for v in values):
                if not all(v is None for v in values):
                    raise StampError(f"cannot concatenate batches with and without {name}")
                kw[name] = None
            else:
                kw[name] = np.concatenate(values)
        return StampBatch(**kw)


def _as_float_stack(arr, name: str, shape=None, nobj=None) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim != 3:
        raise StampError(f"{name} must be a 3-d stack (N, ny, nx)", arr.shape)
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise StampError(f"{name} must be numeric", str(arr.dtype), "float")
    if shape is not None and arr.shape != tuple(shape):
        raise StampError(f"{name} shape must match image", arr.shape, tuple(shape))
    if nobj is not None and arr.shape[0] != nobj:
        raise StampError(f"{name} must have one entry per object", arr.shape[0], nobj)
    if min(arr.shape[1:]) < MIN_STAMP:
        raise StampError(f"{name} stamps are too small", arr.shape[1:],
                         f">= {MIN_STAMP}x{MIN_STAMP}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def _vector(value, n: int, default: float, name: str) -> np.ndarray:
    if value is None:
        return np.full(n, default, dtype=np.float64)
    value = np.asarray(value, dtype=np.float64)
    if value.ndim == 0:
        return np.full(n, float(value))
    if value.shape != (n,):
        raise StampError(f"{name} must have N entries", value.shape, (n,))
    return value.copy()
