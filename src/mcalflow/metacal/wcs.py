"""Pixel <-> sky conventions shared by the engines.

The batch Jacobian is ``[[dudrow, dudcol], [dvdrow, dvdcol]]`` (MEDS order). GalSim's
x is the column and y the row, so ``dudx = dudcol`` and ``dudy = dudrow``.

GalSim is imported where it is used: the Fourier engine with Gaussian kernels never
needs it, and importing it (with astropy) costs ~0.5 s of CPU in every worker process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import galsim


def galsim_wcs(jacobian: np.ndarray) -> galsim.JacobianWCS:
    """The GalSim WCS of one ``(2, 2)`` MEDS-order Jacobian."""
    import galsim

    (dudrow, dudcol), (dvdrow, dvdcol) = np.asarray(jacobian, dtype=float)
    return galsim.JacobianWCS(dudx=dudcol, dudy=dudrow, dvdx=dvdcol, dvdy=dvdrow)


def center_offset(shape: tuple[int, int], row0: float, col0: float) -> galsim.PositionD:
    """Offset (x, y) of the zero-based centre ``(row0, col0)`` from the stamp's true centre."""
    import galsim

    ny, nx = shape
    return galsim.PositionD(col0 - (nx - 1) / 2.0, row0 - (ny - 1) / 2.0)
