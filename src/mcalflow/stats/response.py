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
import xarray as xr

from mcalflow.stats.estimate import (
    jackknife_cov,
    leave_one_out,
    occupied_patches,
    shear_from_sums,
    sum_arrays,
)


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


def _total_response(arrays, step, correct_selection):
    parts = [leave_one_out(arrays[v]) for v in ("n", "e_sel", "n_resp", "e_resp")]
    tot = shear_from_sums(*(p[0] for p in parts), step, correct_selection)
    loo = shear_from_sums(*(p[1] for p in parts), step, correct_selection)
    r_tot = tot.R + tot.RS if correct_selection else tot.R
    r_loo = loo.R + loo.RS if correct_selection else loo.R
    return r_tot[0], r_loo[0]  # drop the (length-1) half axis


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
    sa, sb = a.sel_cut(cut_a), b.sel_cut(cut_b)
    # jackknife both samples over the same patches: align on the union
    da, db = xr.align(sa.dataset, sb.dataset, join="outer", fill_value=0, exclude=["cut"])
    arr_a, arr_b = sum_arrays(type(a)(da)), sum_arrays(type(b)(db))
    ra, ra_loo = _total_response(arr_a, a.step, correct_selection)
    rb, rb_loo = _total_response(arr_b, b.step, correct_selection)
    ra, rb, ra_loo, rb_loo = ra[0], rb[0], ra_loo[:, 0], rb_loo[:, 0]
    occ = occupied_patches(arr_a)[:, 0] | occupied_patches(arr_b)[:, 0]

    def scalar(r1, r2):
        return 0.25 * (r1[..., 0, 0] + r1[..., 1, 1]) * (r2[..., 0, 0] + r2[..., 1, 1])

    rr = np.outer(np.diag(ra), np.diag(rb))
    var = jackknife_cov(scalar(ra_loo, rb_loo)[occ][:, None])[0, 0]
    return TwoPointResponse(ra, rb, rr, float(scalar(ra, rb)), float(np.sqrt(var)), int(occ.sum()))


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
    ia = sums.assoc.index(column)
    arr = sum_arrays(sums)
    occ = occupied_patches(arr)
    loo = {
        v: leave_one_out(arr[v][..., ia]) for v in ("assoc_rwx", "assoc_rw", "assoc_wx", "assoc_w")
    }

    def ratio(num, den, which):
        with np.errstate(divide="ignore", invalid="ignore"):
            return loo[num][which][0] / loo[den][which][0]

    rows = []
    for c in range(len(sums.cuts)):
        row = {}
        for name, num, den in (
            ("mean", "assoc_rwx", "assoc_rw"),
            ("mean_w", "assoc_wx", "assoc_w"),
            ("Rbar", "assoc_rw", "assoc_w"),
        ):
            row[name] = ratio(num, den, 0)[c]
            samples = ratio(num, den, 1)[occ[:, c], c]
            row[f"{name}_err"] = float(np.sqrt(jackknife_cov(samples[:, None])[0, 0]))
        row["npatch"] = int(occ[:, c].sum())
        rows.append(row)
    cols = ["mean", "mean_err", "mean_w", "mean_w_err", "Rbar", "npatch"]
    return pd.DataFrame(rows, index=pd.Index(sums.cuts, name="cut"))[cols]
