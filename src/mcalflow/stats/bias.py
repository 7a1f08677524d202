"""Multiplicative and additive bias: paired-simulation m, c and the m/c and alpha fits.

Bias model (DESIGN.md section 1.4): ``<g_meas> = (1 + m) g_true + c`` and, for the
weak-shear nonlinearity, ``B(gamma) = m + alpha gamma^2``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mcalflow._xr import xr
from mcalflow.stats.estimate import jackknife_cov
from mcalflow.stats.shear import (
    jackknife_covariance,
    jackknife_shear,
    occupied,
    sel,
    total,
)
from mcalflow.stats.sums import ShearSums


def paired_mc(sums, g_true, correct_selection: bool = True) -> pd.DataFrame:
    """m and c from the +g/-g halves of a paired simulation, with jackknife errors.

    ``m = (g+ - g-) / (2 g_true) - 1`` and ``c = (g+ + g-) / 2``. The combined ``m``
    is the least-squares value over the components with nonzero true shear,
    ``sum_i g_i (g+ - g-)_i / 2 / sum_i g_i^2 - 1``; ``m1``/``m2`` are per component
    (NaN where the true shear is zero). Jackknife samples drop a patch from both
    halves at once, so the patch index must be shared by both members of a pair.

    Parameters
    ----------
    sums : ShearSums
        Sums with a ``half`` dim (``"plus"`` sheared by +g_true, ``"minus"`` by -g_true).
    g_true : (float, float)
        True shear (g1, g2) of the plus half.
    correct_selection : bool
        Include the selection response R_S.

    Returns
    -------
    pandas.DataFrame
        Indexed by ``cut``, columns ``m, m_err, m1, m1_err, m2, m2_err, c1, c1_err,
        c2, c2_err, npatch``.
    """
    tot, loo, occ = _paired_params(sums, g_true, correct_selection)
    cols = {}
    for name in tot:
        cols[name] = tot[name].values
        cols[f"{name}_err"] = np.sqrt(jackknife_covariance(loo[name], occupied=occ).values)
    cols["npatch"] = total(occ).values
    return pd.DataFrame(cols, index=pd.Index(sums.cuts, name="cut"))


def _paired_params(
    sums, g_true, correct_selection: bool
) -> tuple[dict[str, xr.Variable], dict[str, xr.Variable], xr.Variable]:
    """m, m1, m2, c1, c2 of a paired design (dim ``cut``), their leave-one-patch-out
    samples (dims ``patch, cut``) and the occupied patches: :func:`paired_mc`'s pieces."""
    if not sums.has_half:
        raise ValueError("paired_mc needs sums with a 'half' dim (from_table(..., half=...))")
    gt = np.asarray(g_true, dtype=np.float64).reshape(2)
    if not np.any(gt != 0):
        raise ValueError(f"g_true must have a nonzero component (got {tuple(gt)})")
    tot, loo = jackknife_shear(sums, correct_selection)
    true = xr.Variable("shear", gt)
    true_nonzero = xr.Variable("shear", np.where(gt != 0, gt, np.nan))  # m_i NaN if g_i = 0

    def params(g: xr.Variable) -> dict[str, xr.Variable]:
        """m, m1, m2, c1, c2 from gamma of both halves (dims half, shear, ...)."""
        plus, minus = sel(g, half="plus"), sel(g, half="minus")
        d, c = 0.5 * (plus - minus), 0.5 * (plus + minus)
        mi = d / true_nonzero - 1.0
        return {
            "m": total(d * true, "shear") / (gt @ gt) - 1.0,
            "m1": sel(mi, shear="g1"),
            "m2": sel(mi, shear="g2"),
            "c1": sel(c, shear="g1"),
            "c2": sel(c, shear="g2"),
        }

    with np.errstate(divide="ignore", invalid="ignore"):
        return params(tot.g), params(loo.g), occupied(sums)


@dataclass(frozen=True)
class LinearFit:
    """Weighted least-squares fit ``y = X beta``."""

    params: np.ndarray  #: best-fit parameters
    cov: np.ndarray  #: parameter covariance
    chi2: float
    dof: int

    @property
    def errors(self) -> np.ndarray:
        """1-sigma parameter errors."""
        return np.sqrt(np.diag(self.cov))


@dataclass(frozen=True)
class MCFit(LinearFit):
    """Fit of ``<g_meas> = (1 + m) g_true + c``."""

    @property
    def m(self) -> float:
        return float(self.params[0])

    @property
    def c(self) -> float:
        return float(self.params[1])

    @property
    def m_err(self) -> float:
        return float(self.errors[0])

    @property
    def c_err(self) -> float:
        return float(self.errors[1])


@dataclass(frozen=True)
class NonlinearFit(LinearFit):
    """Fit of ``B(gamma) = m + alpha gamma^2``."""

    @property
    def m(self) -> float:
        return float(self.params[0])

    @property
    def alpha(self) -> float:
        return float(self.params[1])

    @property
    def m_err(self) -> float:
        return float(self.errors[0])

    @property
    def alpha_err(self) -> float:
        return float(self.errors[1])


def weighted_lstsq(X: np.ndarray, y: np.ndarray, sigma: np.ndarray) -> LinearFit:
    """Weighted least squares with known Gaussian errors ``sigma`` on ``y``.

    The covariance is ``(X^T W X)^-1`` with ``W = diag(1 / sigma^2)`` (not rescaled
    by chi2; compare ``chi2`` with ``dof`` to judge the errors).
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).ravel()
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), y.shape)
    if np.any(~np.isfinite(sigma)) or np.any(sigma <= 0):
        raise ValueError("errors must be finite and positive")
    if X.shape[0] < X.shape[1]:
        raise ValueError(f"need at least {X.shape[1]} points for the fit (got {X.shape[0]})")
    Xw = X / sigma[:, None]
    yw = y / sigma
    cov = np.linalg.inv(Xw.T @ Xw)
    beta = cov @ (Xw.T @ yw)
    chi2 = float(np.sum((yw - Xw @ beta) ** 2))
    return LinearFit(beta, cov, chi2, X.shape[0] - X.shape[1])


def fit_mc(g_true, g_meas, g_err) -> MCFit:
    """Fit ``<g_meas> = (1 + m) g_true + c`` over many fields (one component).

    Parameters
    ----------
    g_true, g_meas, g_err : array_like, shape (n,)
        True shear, measured shear and its 1-sigma error per field.

    Returns
    -------
    MCFit
        ``m, m_err, c, c_err`` (and ``cov``, ``chi2``, ``dof``).
    """
    gt = np.asarray(g_true, dtype=np.float64).ravel()
    fit = weighted_lstsq(np.column_stack([gt, np.ones_like(gt)]), g_meas, g_err)
    # slope is 1 + m: shift the parameter, the covariance is unchanged
    return MCFit(fit.params - np.array([1.0, 0.0]), fit.cov, fit.chi2, fit.dof)


def fit_nonlinear(gamma_true, B, B_err) -> NonlinearFit:
    """Fit the weak-shear nonlinearity ``B(gamma) = m + alpha gamma^2``.

    Parameters
    ----------
    gamma_true, B, B_err : array_like, shape (n,)
        True shear, measured multiplicative bias at that shear and its error.

    Returns
    -------
    NonlinearFit
        ``m, m_err, alpha, alpha_err`` (and ``cov``, ``chi2``, ``dof``).
    """
    g = np.asarray(gamma_true, dtype=np.float64).ravel()
    fit = weighted_lstsq(np.column_stack([np.ones_like(g), g**2]), B, B_err)
    return NonlinearFit(fit.params, fit.cov, fit.chi2, fit.dof)


def nonlinear_jackknife(
    runs: Sequence[tuple[tuple[float, float], ShearSums]],
    cut: str,
    correct_selection: bool = True,
) -> tuple[NonlinearFit, pd.DataFrame]:
    """``B(gamma) = m + alpha gamma^2`` from paired runs of the same objects at several
    shears, with a joint jackknife over their common patches.

    Runs of one seed at different shears hold the same galaxies and the same noise, so
    their ``m`` are strongly correlated and ``alpha`` is far better known than the
    independent errors of :func:`fit_nonlinear` say. Here each leave-one-patch-out
    sample drops patch ``k`` from every run at once and is fitted with the weights of
    the full sample (1 / sigma_m^2, fixed, so every sample is the same linear estimator);
    the parameter covariance is the jackknife covariance of the samples' fits, and
    ``chi2`` uses the jackknife covariance of the ``B`` values.

    Parameters
    ----------
    runs : sequence of ((float, float), ShearSums)
        True shear of the plus half and the paired sums of each run, at least two
        different ``|g|``; the same patches (same ``npatch``) in every run.
    cut : str
        The cut (one of every run's cuts).
    correct_selection : bool
        Include the selection response R_S.

    Returns
    -------
    (NonlinearFit, pandas.DataFrame)
        The fit, and per run ``gamma``, ``B``, ``B_err`` (its own jackknife error).
    """
    if len(runs) < 2:
        raise ValueError(f"need runs at two or more shears (got {len(runs)})")
    npatch = {sums.dataset.sizes["patch"] for _, sums in runs}
    if len(npatch) != 1:
        raise ValueError(f"the runs must share their patches (npatch {sorted(npatch)})")
    gamma, b_tot, b_loo, use = [], [], [], None
    for g_true, sums in runs:
        if cut not in sums.cuts:
            raise ValueError(f"cut {cut!r} is not among a run's cuts {list(sums.cuts)}")
        tot, loo, occ = _paired_params(sums, g_true, correct_selection)
        i = list(sums.cuts).index(cut)
        gamma.append(float(np.hypot(*g_true)))
        b_tot.append(float(tot["m"].values[i]))
        b_loo.append(loo["m"].transpose("patch", "cut").values[:, i])
        occ_i = occ.transpose("patch", "cut").values[:, i]
        use = occ_i if use is None else use & occ_i
    g, b, samples = np.array(gamma), np.array(b_tot), np.column_stack(b_loo)[use]
    if np.unique(g).size < 2:
        raise ValueError(f"need two or more different |g| (got {sorted(set(gamma))})")
    cov_b = jackknife_cov(samples)  # of the B values
    sigma = np.sqrt(np.diag(cov_b))
    X = np.column_stack([np.ones_like(g), g**2]) / sigma[:, None]
    solve = np.linalg.pinv(X) / sigma  # B -> (m, alpha), the same linear map for all
    params = solve @ b
    cov = jackknife_cov(samples @ solve.T)
    resid = b - np.column_stack([np.ones_like(g), g**2]) @ params
    chi2 = float(resid @ np.linalg.pinv(cov_b) @ resid)
    table = pd.DataFrame({"gamma": g, "B": b, "B_err": sigma})
    return NonlinearFit(params, cov, chi2, g.size - 2), table
