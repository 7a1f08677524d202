"""Shape estimators: adaptive moments, fixed-weight moments, Gaussian fit.

Every estimator takes batched ``image, weight (N, ny, nx)``, ``jacobian (N, 2, 2)``,
``row0, col0 (N,)`` and returns a dict of length-N arrays with the keys
:data:`~mcalflow.measure.result.RESULT_KEYS`, the fields of the one result record
:data:`~mcalflow.measure.result.RESULT_DTYPE` that the numba kernels fill; per-object
failures are flagged with the bits of :mod:`mcalflow.flags`, never raised. The
estimators a config can name are :data:`mcalflow.registry.ESTIMATORS`
(:func:`~mcalflow.measure.dispatch.run_estimator`).
"""

from mcalflow.measure.am import admom
from mcalflow.measure.gauss import fit_gauss
from mcalflow.measure.model import model_flux_s2n, render_gauss
from mcalflow.measure.result import RESULT_DTYPE, RESULT_KEYS
from mcalflow.measure.wmom import wmom

__all__ = ["admom", "wmom", "fit_gauss", "render_gauss", "model_flux_s2n", "RESULT_KEYS",
           "RESULT_DTYPE"]
