"""The one entry point of the image operations: a StampBatch in, the metacal images of
every requested type out (:func:`get_metacal`), with their weights and kernels.

It fills masked pixels, makes the reconvolution kernels and the fixnoise fields, and
hands the batch to the configured engine (:data:`mcalflow.registry.ENGINES`; the contract
is :class:`~mcalflow.metacal.engine.Engine`). It knows nothing of catalogs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcalflow import flags as F
from mcalflow.config import MetacalConfig
from mcalflow.metacal.engine import Engine
from mcalflow.metacal.fixnoise import fixnoise_fields
from mcalflow.metacal.kernels import Kernels, make_kernels, psf_moments
from mcalflow.metacal.missing import replace_masked
from mcalflow.registry import ENGINES
from mcalflow.stamps import StampBatch


@dataclass(frozen=True, eq=False)
class MetacalImages:
    """Metacal images of a batch.

    Attributes
    ----------
    types : tuple of str
    images : ndarray (ntypes, N, ny, nx)
        Zero for objects with ``flags != 0``.
    weight : ndarray (N, ny, nx)
        Weight of the metacal images: the (filled) input weight, halved with fixnoise
        because the added noise field doubles the variance.
    kernels : Kernels
    psf_mom : dict of ndarray
        Adaptive moments of the PSF images.
    mfrac : ndarray (N,)
        Fraction of pixels replaced by the Gaussian model.
    flags : ndarray (N,)
        Object-level flags (input, PSF, mask, metacal).
    """

    types: tuple[str, ...]
    images: np.ndarray
    weight: np.ndarray
    kernels: Kernels
    psf_mom: dict
    mfrac: np.ndarray
    flags: np.ndarray

    def image(self, mtype: str) -> np.ndarray:
        """The ``(N, ny, nx)`` images of one type."""
        return self.images[self.types.index(mtype)]


def get_metacal(batch: StampBatch, config: MetacalConfig | None = None) -> MetacalImages:
    """Make the metacal images of a batch.

    Parameters
    ----------
    batch : StampBatch
    config : MetacalConfig, optional
        Kernel, step, fixnoise, seed, engine and types; defaults when omitted.

    Returns
    -------
    MetacalImages
    """
    config = config or MetacalConfig()
    engine: Engine = ENGINES.load(config.engine)
    flags = batch.input_flags.copy()
    psf_mom = psf_moments(batch.psf, batch.jacobian, batch.psf_row0, batch.psf_col0)
    flags[psf_mom["flags"] != 0] |= F.PSF_FAILURE
    kernels = make_kernels(config.kernel, batch.psf, batch.jacobian, batch.psf_row0,
                           batch.psf_col0, config.step, psf_mom=psf_mom)
    flags |= kernels.flags

    image, weight, mfrac, mflags = replace_masked(
        batch.image, batch.weight, batch.bmask, batch.jacobian, batch.row0, batch.col0,
        symmetrize=config.symmetrize_mask,
    )
    flags |= mflags
    flags[mfrac > config.max_mfrac] |= F.TOO_MANY_MASKED

    todo = np.flatnonzero(flags == 0)
    noise = None
    if config.fixnoise and len(todo):
        noise = fixnoise_fields(batch.weight[todo], batch.ids[todo], config.seed,
                                None if batch.noise is None else batch.noise[todo])
    if len(todo):
        # the engine sees the objects to process, with their filled images
        filled = batch.with_arrays(image=image)
        if len(todo) < len(batch):
            filled = filled.subset(todo)
        out, ok = engine(filled, kernels.subset(todo), config, noise)
        out[:, ~ok] = 0.0
        flags[todo[~ok]] |= F.METACAL_FAILURE
    if len(todo) and len(todo) == len(batch):
        images = out  # the common case: no copy of the (ntypes, N, ny, nx) stack
    else:
        images = np.zeros((len(config.types),) + image.shape)
        if len(todo):
            images[:, todo] = out
    if config.fixnoise:
        weight = 0.5 * weight
    return MetacalImages(types=config.types, images=images, weight=weight, kernels=kernels,
                         psf_mom=psf_mom, mfrac=mfrac, flags=flags)
