"""Responses for two-point functions and response-weighted means, from sums only.

- Two-point functions of shapes from samples a and b respond with ``<R_a><R_b>``
  (auto-correlation: ``<R>^2``); the mean response of a sample includes ``R_S``
  unless ``correct_selection=False``.
- Associated quantities (redshifts) of a selected sample are averaged with the
  per-object weight ``Rbar = (R11 + R22) / 2`` (paper section 5); the sums are made by
  ``ShearSums.from_table(..., assoc=[...])``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mcalflow._xr import xr
from mcalflow.stats.shear import (
    jackknife_covariance,
    jackknife_shear,
    leave_one_out,
    occupied,
    sel,
    total,
    variables,
)
from mcalflow.stats.sums import ShearSums

#: the sums behind response-weighted means (see :mod:`mcalflow.stats.sums`)
ASSOC_VARS = ("assoc_rwx", "assoc_rw", "assoc_wx", "assoc_w")


@dataclass(frozen=True)
class TwoPointResponse:
    """``<R_a><R_b>`` with jackknife errors.

    Attributes
    ----------
    R_a, R_b : ndarray (2, 2)
        Mean total responses of the two samples.
    RR : ndarray (2, 2)
        ``RR[i, j] = R_a[i, i] R_b[j, j]``: divides the correlation of e_i (a) with
        e_j (b).
    RR_scalar, RR_scalar_err : float
        ``Rbar_a Rbar_b`` with ``Rbar = (R11 + R22) / 2`` (for xi_+/-), and its error.
    npatch : int
        Patches used by the jackknife.
    """

    R_a: np.ndarray
    R_b: np.ndarray
    RR: np.ndarray
    RR_scalar: float
    RR_scalar_err: float
    npatch: int


def two_point_response(
    a, b=None, cut_a: str | None = None, cut_b: str | None = None, correct_selection=True
) -> TwoPointResponse:
    """The response ``<R_a><R_b>`` of a two-point function, with jackknife errors.

    Parameters
    ----------
    a : ShearSums
        Sums of sample a (unpaired).
    b : ShearSums, optional
        Sums of sample b; defaults to ``a`` (then ``cut_b`` may pick another cut).
    cut_a, cut_b : str, optional
        Cut labels; default the first cut of each. ``cut_b`` defaults to ``cut_a``
        when ``b`` is ``a``.
    correct_selection : bool
        Include ``R_S`` in each mean response.
    """
    b = a if b is None else b
    if a.has_half or b.has_half:
        raise ValueError("two_point_response needs unpaired sums (no 'half' dim)")
    cut_a = a.cuts[0] if cut_a is None else cut_a
    cut_b = (cut_a if b is a else b.cuts[0]) if cut_b is None else cut_b
    # one cut each (dropped: the two may differ), both over the same patches (the union)
    sa, sb = a.sel_cut(cut_a).dataset, b.sel_cut(cut_b).dataset
    da, db = xr.align(sa, sb, join="outer", fill_value=0, exclude=["cut"])
    sa, sb = ShearSums(da), ShearSums(db)

    def mean_response(sums: ShearSums) -> tuple[xr.Variable, xr.Variable]:
        """<R> of the one cut, and without each patch."""
        tot, loo = jackknife_shear(sums, correct_selection)
        return tot.response.isel(cut=0), loo.response.isel(cut=0)

    (ra, ra_loo), (rb, rb_loo) = mean_response(sa), mean_response(sb)
    occ = (occupied(sa) | occupied(sb)).isel(cut=0)

    def trace(r: xr.Variable) -> xr.Variable:
        return sel(r, comp="e1", shear="g1") + sel(r, comp="e2", shear="g2")

    def scalar(r1: xr.Variable, r2: xr.Variable) -> xr.Variable:
        return 0.25 * trace(r1) * trace(r2)

    rr_scalar = float(scalar(ra, rb).values)
    err = float(np.sqrt(jackknife_covariance(scalar(ra_loo, rb_loo), occupied=occ).values))
    ra, rb = (r.transpose("comp", "shear").values for r in (ra, rb))
    rr = np.outer(np.diag(ra), np.diag(rb))  # RR[i, j] = R_a[i, i] R_b[j, j]
    return TwoPointResponse(ra, rb, rr, rr_scalar, err, int(occ.data.sum()))


def response_weighted_mean(sums, column: str | None = None) -> pd.DataFrame:
    """Mean of an associated column weighted by ``w Rbar``, with jackknife errors.

    Parameters
    ----------
    sums : ShearSums
        Made with ``assoc=[column, ...]`` (unpaired).
    column : str, optional
        Associated column; defaults to the first.

    Returns
    -------
    pandas.DataFrame
        Indexed by ``cut``: ``mean`` (``sum w Rbar x / sum w Rbar``), ``mean_err``,
        ``mean_w`` (plain weighted mean ``sum w x / sum w``), ``mean_w_err``,
        ``Rbar`` (``sum w Rbar / sum w``), ``npatch``.
    """
    if not sums.assoc:
        raise ValueError("no associated columns: build with from_table(..., assoc=[...])")
    if sums.has_half:
        raise ValueError("response_weighted_mean needs unpaired sums (no 'half' dim)")
    column = sums.assoc[0] if column is None else column
    if column not in sums.assoc:
        raise ValueError(f"unknown associated column {column!r}; have {sums.assoc}")
    tot, loo = leave_one_out(variables(sums.dataset.sel(assoc=column), ASSOC_VARS))
    occ = occupied(sums)
    cols = {}
    with np.errstate(divide="ignore", invalid="ignore"):
        for name, num, den in (
            ("mean", "assoc_rwx", "assoc_rw"),
            ("mean_w", "assoc_wx", "assoc_w"),
        ):
            cols[name] = (tot[num] / tot[den]).values
            var = jackknife_covariance(loo[num] / loo[den], occupied=occ)
            cols[f"{name}_err"] = np.sqrt(var.values)
        cols["Rbar"] = (tot["assoc_rw"] / tot["assoc_w"]).values
    cols["npatch"] = total(occ).values
    return pd.DataFrame(cols, index=pd.Index(sums.cuts, name="cut"))
