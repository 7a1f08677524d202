"""Shear estimates from ShearSums alone (DESIGN.md section 1.3), with jackknife errors.

    <R_gamma>_ij = (<e_i^{jp}>^S - <e_i^{jm}>^S) / (2 step)
    <R_S>_ij     = (<e_i>^{S_jp} - <e_i>^{S_jm}) / (2 step)
    gamma        = (<R_gamma> + <R_S>)^{-1} <e>^S

The formulas and the jackknife live in :mod:`mcalflow.stats.shear` (in named dims);
this module turns them into the per-cut table. Jackknife: the leave-one-out sums are
``total - patch_k``; only patches holding objects (for that cut, in either half) are
resampled, with the standard factor ``(K - 1) / K``. Everything costs O(patches), never
O(objects).

:func:`sum_arrays`, :func:`leave_one_out` and :func:`shear_from_sums` are the same
computation on plain numpy arrays with positional axes, for callers that hold arrays
(the dashboard's per-patch values).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mcalflow._xr import xr
from mcalflow.stats import shear
from mcalflow.stats.shear import (
    SHEARS,
    jackknife_covariance,
    jackknife_shear,
    occupied,
    sel,
    variables,
)
from mcalflow.stats.sums import COMPS, HALVES


def estimate(sums, correct_selection: bool = True) -> pd.DataFrame:
    """Per-cut (and per-half) shear estimate with jackknife covariance.

    Parameters
    ----------
    sums : ShearSums
    correct_selection : bool
        Include the selection response ``R_S``; False omits it (and its columns).

    Returns
    -------
    pandas.DataFrame
        Indexed by ``cut`` (``(half, cut)`` for paired sums), columns ``N`` (objects),
        ``sum_w``, ``n_eff``, ``sigma_e``, ``e1, e2``, ``R11, R12, R21, R22``,
        ``RS11 .. RS22`` (if corrected), ``g1, g2``, ``g1_err, g2_err``, ``cov_g12``,
        ``npatch`` (occupied patches used by the jackknife).
    """
    tot, loo = jackknife_shear(sums, correct_selection)
    occ = occupied(sums)
    noshear = {
        name: shear.total(sel(v, type="noshear"))
        for name, v in variables(sums.dataset, ("nobj", "n", "w2", "ee_sel")).items()
    }
    n = noshear["n"]
    with np.errstate(divide="ignore", invalid="ignore"):
        var_e = noshear["ee_sel"] / n - tot.e**2  # per component
        cols = {
            "N": noshear["nobj"],
            "sum_w": n,
            "n_eff": n**2 / noshear["w2"],
            "sigma_e": np.sqrt(0.5 * (sel(var_e, comp="e1") + sel(var_e, comp="e2"))),
            "e1": sel(tot.e, comp="e1"),
            "e2": sel(tot.e, comp="e2"),
        }
    names = [("R", tot.R)] + ([("RS", tot.RS)] if correct_selection else [])
    for name, resp in names:
        for i, comp in enumerate(COMPS):
            for j, shr in enumerate(SHEARS):
                cols[f"{name}{i + 1}{j + 1}"] = sel(resp, comp=comp, shear=shr)
    var_g = jackknife_covariance(loo.g, occupied=occ)  # var(g1), var(g2): dim shear
    cols.update(
        g1=sel(tot.g, shear="g1"),
        g2=sel(tot.g, shear="g2"),
        g1_err=np.sqrt(sel(var_g, shear="g1")),
        g2_err=np.sqrt(sel(var_g, shear="g2")),
        cov_g12=jackknife_covariance(sel(loo.g, shear="g1"), sel(loo.g, shear="g2"), occ),
        npatch=shear.total(occ),
    )
    cuts = sums.cuts
    if sums.has_half:  # rows (half, cut), halves in the order of LABELS
        rows = {"half": len(HALVES), "cut": len(cuts)}
        index = pd.MultiIndex.from_tuples([(h, c) for h in HALVES for c in cuts], names=list(rows))
    else:
        rows = {"cut": len(cuts)}
        index = pd.Index(cuts, name="cut")
    # set_dims: a column without a half (npatch) is the same for both halves
    data = {
        k: (v if v.dims == tuple(rows) else v.set_dims(rows)).data.ravel() for k, v in cols.items()
    }
    return pd.DataFrame(data, index)


def jackknife_cov(samples: np.ndarray) -> np.ndarray:
    """Jackknife covariance ``(K-1)/K sum_k (x_k - xbar)(x_k - xbar)^T`` of ``[K, p]``.

    The array form of :func:`mcalflow.stats.shear.jackknife_covariance`; NaN for K < 2.
    """
    samples = np.asarray(samples, dtype=np.float64)
    x = xr.Variable(("sample", "row"), samples)
    y = xr.Variable(("sample", "col"), samples)
    return jackknife_covariance(x, y, dim="sample").transpose("row", "col").values


def format_table(table: pd.DataFrame, columns=None) -> str:
    """Printable string of an estimate (or m/c) table, in scientific notation."""
    cols = list(table.columns) if columns is None else list(columns)

    def fmt(x):
        if isinstance(x, int | np.integer):
            return f"{x:d}"
        return f"{x: .4e}"

    return table[cols].to_string(formatters={c: fmt for c in cols})


# --- the same on numpy arrays with positional axes ------------------------------------


@dataclass(frozen=True)
class Shear:
    """Shear statistics from one set of sums; arrays broadcast over leading dims."""

    e: np.ndarray  #: <e>^S, [..., comp]
    R: np.ndarray  #: <R_gamma>, [..., i, j]
    RS: np.ndarray  #: <R_S>, [..., i, j]
    g: np.ndarray  #: gamma, [..., comp]


def sum_arrays(sums) -> dict[str, np.ndarray]:
    """The sums as numpy arrays with dims ``(half, patch, cut, type[, comp|assoc])``.

    Unpaired sums get a leading ``half`` axis of length 1.
    """
    ds = sums.dataset
    out = {}
    for name, da in ds.data_vars.items():
        arr = da.transpose(
            *[d for d in ("half", "patch", "cut", "type", "comp", "assoc") if d in da.dims]
        ).values
        out[name] = arr if "half" in da.dims else arr[None]
    return out


def leave_one_out(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total over patches ``[half, ...]`` and leave-one-out sums ``[half, patch, ...]``.

    The array form of :func:`mcalflow.stats.shear.leave_one_out` (axis 1 is ``patch``).
    """
    arr = np.asarray(arr)
    dims = ("half", "patch", *(f"axis{k}" for k in range(2, arr.ndim)))
    total, loo = shear.leave_one_out({"x": xr.Variable(dims, arr)})
    return total["x"].transpose(*dims[:1], *dims[2:]).values, loo["x"].transpose(*dims).values


def shear_from_sums(n, e_sel, n_resp, e_resp, step: float, correct_selection: bool = True):
    """Mean shape, responses and shear from sums with a trailing ``type`` (and comp) axis.

    The array form of :func:`mcalflow.stats.shear.shear_stats`.

    Parameters
    ----------
    n, n_resp : ndarray [..., type]
        Types in the order of :data:`mcalflow.config.TYPES`; the same leading dims for
        all four arrays.
    e_sel, e_resp : ndarray [..., type, comp]
    step : float
        Metacal step; Delta gamma = 2 step.
    correct_selection : bool
        Include the selection response R_S.

    Returns
    -------
    Shear
    """
    lead = tuple(f"axis{k}" for k in range(np.ndim(n) - 1))
    sums = {
        "n": xr.Variable((*lead, "type"), n),
        "e_sel": xr.Variable((*lead, "type", "comp"), e_sel),
        "n_resp": xr.Variable((*lead, "type"), n_resp),
        "e_resp": xr.Variable((*lead, "type", "comp"), e_resp),
    }
    s = shear.shear_stats(sums, step, correct_selection)
    return Shear(
        e=s.e.transpose(*lead, "comp").values,
        R=s.R.transpose(*lead, "comp", "shear").values,
        RS=s.RS.transpose(*lead, "comp", "shear").values,
        g=s.g.transpose(*lead, "shear").values,
    )
