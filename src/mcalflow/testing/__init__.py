"""Helpers for testing code that uses mcalflow (as :mod:`xarray.testing` is for xarray).

mcalflow's own tests use them, and so can yours: fake inputs of known content, reference
computations that need no pipeline, and assertions that say which variable or column
differs.

Fake stamp batches (GalSim scenes, :mod:`mcalflow.testing.stamps`; GalSim is imported on
first use):

- :func:`exponential_batch`: exponential galaxies under a Moffat PSF, optionally noisy
  and in rings of four orientations (the galaxies of ``mcalflow demo``);
- :func:`ring_batch`: noiseless exponential and de Vaucouleurs galaxies in rings, on any
  WCS and stamp size (the noiseless shear-recovery scene);
- :func:`star_batch`, :func:`noise_batch`: the PSF itself, and pure noise;
- :func:`draw_stamp`, :func:`rotated_jacobian`, :data:`PSF`, :data:`PIXEL_SCALE`: the
  pieces they are made of.

Synthetic catalogs and sums (no images, :mod:`mcalflow.testing.catalogs`):

- :func:`synthetic_catalog`: metacal catalog columns with a known response and a
  selection that only the selection response corrects;
- :func:`synthetic_sums`, :func:`paired_synthetic_sums`: :class:`~mcalflow.stats.ShearSums`
  of such catalogs (paired: the same galaxies sheared by +g and -g);
- :func:`brute_force_shear`: ``<e>``, ``R_gamma``, ``R_S`` and the shear straight from
  the catalog rows (DESIGN.md section 1.3), to check estimates against.

Assertions (:mod:`mcalflow.testing.assertions`):

- :func:`assert_sums_equal`, :func:`assert_sums_allclose`: two ShearSums;
- :func:`assert_tables_equal`: two catalog tables, column by column, bit for bit;
- :func:`assert_batches_equal`: two StampBatches, field by field.
"""

from __future__ import annotations

from mcalflow._lazy import lazy_getattr

_STAMPS = "mcalflow.testing.stamps"
_CATALOGS = "mcalflow.testing.catalogs"
_ASSERTIONS = "mcalflow.testing.assertions"

_WHERE = {
    "PIXEL_SCALE": _STAMPS,
    "PIXEL_JACOBIAN": _STAMPS,
    "PSF": _STAMPS,
    "PSF_SIZE": _STAMPS,
    "STAMP": _STAMPS,
    "draw_stamp": _STAMPS,
    "exponential_batch": _STAMPS,
    "noise_batch": _STAMPS,
    "ring_batch": _STAMPS,
    "rotated_jacobian": _STAMPS,
    "star_batch": _STAMPS,
    "BruteForceShear": _CATALOGS,
    "brute_force_shear": _CATALOGS,
    "paired_synthetic_sums": _CATALOGS,
    "synthetic_catalog": _CATALOGS,
    "synthetic_sums": _CATALOGS,
    "assert_batches_equal": _ASSERTIONS,
    "assert_sums_allclose": _ASSERTIONS,
    "assert_sums_equal": _ASSERTIONS,
    "assert_tables_equal": _ASSERTIONS,
}

__all__ = sorted(_WHERE)

__getattr__ = lazy_getattr(__name__, _WHERE)


def __dir__() -> list[str]:
    return __all__
