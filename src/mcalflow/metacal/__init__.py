"""Metacal image operations: kernels, missing-data fill, fixnoise, engines.

:func:`get_metacal` (:mod:`~mcalflow.metacal.images`) is the one entry point: a
StampBatch in, the metacal images of every requested type out, with their weights and
kernels. It knows nothing of catalogs.
"""

from mcalflow.metacal.images import MetacalImages, get_metacal
from mcalflow.metacal.kernels import Kernels, make_kernels, psf_moments

__all__ = ["MetacalImages", "get_metacal", "make_kernels", "psf_moments", "Kernels"]
