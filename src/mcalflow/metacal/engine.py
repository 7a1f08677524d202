"""The contract between :func:`~mcalflow.metacal.images.get_metacal` and a metacal engine.

An engine makes the metacal images of a batch: deconvolve each image by its PSF, shear it
about the object centre in the sky frame, reconvolve by the kernel and sample the pixel
centres, for every type of the config; with a fixnoise field, add the field's metacal
image made with the PSF rotated by
:data:`~mcalflow.metacal.fixnoise.NOISE_PSF_ROTATION_DEG` and the opposite shear. The
engines are listed in :data:`mcalflow.registry.ENGINES`:
:func:`~mcalflow.metacal.engine_galsim.metacal_galsim` (GalSim profiles per object, the
reference) and :func:`~mcalflow.metacal.engine_fourier.metacal_fourier` (batched FFTs,
checked against it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import numpy as np

    from mcalflow.config import MetacalConfig
    from mcalflow.metacal.kernels import Kernels
    from mcalflow.stamps import StampBatch


class Engine(Protocol):
    """A metacal engine: ``engine(batch, kernels, config, noise) -> (images, ok)``.

    Parameters
    ----------
    batch : StampBatch
        The objects to process (N of them), masked pixels already replaced in ``image``.
        The engine reads ``image``, ``psf`` (unit sum), ``jacobian``, ``row0``, ``col0``
        (shears are applied about this centre), ``psf_row0`` and ``psf_col0``; it ignores
        the weights, masks and ``noise`` (the fixnoise field comes as ``noise``).
    kernels : Kernels
        The reconvolution kernel of every object of ``batch``.
    config : MetacalConfig
        ``types`` (what to make, in order) and ``step`` (the shear step).
    noise : ndarray (N, ny, nx), optional
        fixnoise field of every object; when given, its rotated metacal image is added.

    Returns
    -------
    images : ndarray (ntypes, N, ny, nx) float64
        The metacal images in ``config.types`` order.
    ok : ndarray (N,) bool
        False where an object could not be processed (its images are zero). Nothing
        raises for one object.
    """

    def __call__(
        self,
        batch: StampBatch,
        kernels: Kernels,
        config: MetacalConfig,
        noise: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]: ...
