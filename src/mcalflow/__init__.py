"""mcalflow: weak-lensing shear measurement by metacalibration, at catalog scale.

The public API is small: :class:`StampBatch` holds cutouts, :class:`MetacalConfig`
holds the knobs, :func:`measure_batch` turns one into a catalog table. Names are
imported lazily so ``import mcalflow.stats`` does not pull in GalSim and numba.
"""

from __future__ import annotations

from mcalflow._lazy import lazy_getattr

__all__ = ["StampBatch", "StampError", "MetacalConfig", "measure_batch", "TYPES"]
__version__ = "0.1.0"

_WHERE = {
    "StampBatch": "mcalflow.stamps",
    "StampError": "mcalflow.stamps",
    "MetacalConfig": "mcalflow.config",
    "TYPES": "mcalflow.config",
    "measure_batch": "mcalflow.measurement",
}


__getattr__ = lazy_getattr(__name__, _WHERE)
