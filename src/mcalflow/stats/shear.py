"""The formulas of DESIGN.md section 1.3 in named dimensions, and their jackknife.

    <R_gamma>_ij = (<e_i^{jp}>^S - <e_i^{jm}>^S) / (2 step)     e of type jp/jm, noshear cut
    <R_S>_ij     = (<e_i>^{S_jp} - <e_i>^{S_jm}) / (2 step)     noshear e, cut with type jp/jm
    gamma        = (<R_gamma> + <R_S>)^{-1} <e>^S

are written once, here, on the variables of a :class:`~mcalflow.stats.sums.ShearSums`
Dataset by dimension name (``patch``, ``cut``, ``type``, ``comp`` and, for paired
simulations, ``half``), and used by :mod:`~mcalflow.stats.estimate`,
:mod:`~mcalflow.stats.response` and :mod:`~mcalflow.stats.bias`. The index ``i`` of
``R_ij`` is ``comp`` (``e1``, ``e2``), the index ``j`` is ``shear`` (``g1``, ``g2``), so
the shear ``gamma`` has the dim ``shear``. Every formula broadcasts over the dims it does
not name, so one call covers all cuts, halves and leave-one-out samples.

Jackknife (:func:`jackknife_shear`): the leave-one-out sums are ``total - sums`` over
``patch`` (:func:`leave_one_out`); only patches holding objects are resampled
(:func:`occupied`), with the factor ``(K - 1) / K`` (:func:`jackknife_covariance`).
Everything costs O(patches x cuts), never O(objects).

The arithmetic is on :class:`xarray.Variable` (named dims, no indexes): labels are
resolved once by :func:`variables`, which puts every labelled dim in the order of
:data:`LABELS`, and :func:`sel` selects by label from there. A ``DataArray`` aligns its
indexes at every operation (~0.3 ms each here), which made a Dataset-level version of the
same formulas 5-10x slower than the numpy code it replaced, and the dashboard and
``summarize`` evaluate them per cut. For the same reason :func:`sel` and :func:`total`
index and sum the named axis directly (xarray's generic indexing and reduction cost
~15-70 us a call on arrays this small), and the 2x2 solve and the jackknife covariance
are small numpy kernels over core dims (``xr.apply_ufunc``, as ``np.linalg`` works on the
last axes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mcalflow._xr import xr
from mcalflow.config import TYPES
from mcalflow.stats.sums import COMPS, HALVES, ShearSums

SHEARS = ("g1", "g2")
#: labels of the dims the formulas select on, in the order :func:`variables` holds them
LABELS: dict[str, tuple[str, ...]] = {
    "type": TYPES,
    "comp": COMPS,
    "shear": SHEARS,
    "half": HALVES,
}
#: the metacal types sheared by +step / -step along each shear component j (dim ``shear``)
PLUS = xr.Variable("shear", ["1p", "2p"])
MINUS = xr.Variable("shear", ["1m", "2m"])
#: the sums the shear statistics read
SHEAR_VARS = ("n", "e_sel", "n_resp", "e_resp")

_POSITION = {dim: {label: i for i, label in enumerate(labels)} for dim, labels in LABELS.items()}


def variables(ds: xr.Dataset, names: Sequence[str]) -> dict[str, xr.Variable]:
    """Variables of a sums Dataset, the labels of each labelled dim in :data:`LABELS` order.

    Parameters
    ----------
    ds : xarray.Dataset
        A ShearSums Dataset (or a selection of one).
    names : sequence of str
        Variables to return.

    Returns
    -------
    dict of str to xarray.Variable
        The variables by name (views, not copies: do not modify in place).
    """
    indexes = ds.indexes
    order = {
        dim: list(labels)
        for dim, labels in LABELS.items()
        if dim in indexes and tuple(indexes[dim]) != labels
    }
    if order:  # never for sums made by ShearSums; a Dataset built by hand may differ
        ds = ds[list(names)]
        ds = ds.sel({dim: labels for dim, labels in order.items() if dim in ds.dims})
    return {name: ds.variables[name] for name in names}


def sel(var: xr.Variable, **labels: str | xr.Variable) -> xr.Variable:
    """``var`` at labels of its labelled dims, as ``DataArray.sel``.

    Parameters
    ----------
    var : xarray.Variable
        From :func:`variables` (or computed from them).
    **labels : str or xarray.Variable
        ``dim=label``; a 1-d Variable of labels (such as :data:`PLUS`) selects one entry
        per label and puts the Variable's own dim in place of ``dim``.

    Returns
    -------
    xarray.Variable
        A view of ``var``'s data where the labels are single.
    """
    dims, data = var.dims, var.data
    for dim, label in labels.items():
        axis, pos = dims.index(dim), _POSITION[dim]
        if isinstance(label, xr.Variable):
            (new,) = label.dims
            data = np.take(data, [pos[x] for x in label.values], axis=axis)
            dims = (*dims[:axis], new, *dims[axis + 1 :])
        else:
            data = data[(slice(None),) * axis + (pos[label],)]
            dims = (*dims[:axis], *dims[axis + 1 :])
    return xr.Variable(dims, data)


def total(var: xr.Variable, dim: str = "patch") -> xr.Variable:
    """``var`` summed over ``dim`` (NaN propagates), as ``var.sum(dim, skipna=False)``."""
    return xr.Variable(
        tuple(d for d in var.dims if d != dim), var.data.sum(axis=var.get_axis_num(dim))
    )


def leave_one_out(
    sums: Mapping[str, xr.Variable], dim: str = "patch"
) -> tuple[dict[str, xr.Variable], dict[str, xr.Variable]]:
    """Totals over ``dim`` and the leave-one-out sums ``total - sums``.

    Parameters
    ----------
    sums : mapping of str to xarray.Variable
        Plain sums with the dim ``dim``.
    dim : str
        The jackknife dim.

    Returns
    -------
    total : dict of str to xarray.Variable
        ``sums`` summed over ``dim`` (which it no longer has).
    loo : dict of str to xarray.Variable
        ``total - sums``: entry ``k`` of ``dim`` is the sum without patch ``k``.
    """
    tot = {name: total(v, dim) for name, v in sums.items()}
    # in the dim order of the sums (broadcasting differently ordered Variables costs more)
    return tot, {name: (tot[name] - v).transpose(*v.dims) for name, v in sums.items()}


@dataclass(frozen=True)
class ShearStats:
    """Mean shape, responses and shear of one set of sums (DESIGN.md section 1.3).

    Each is an :class:`xarray.Variable` with the dims of the sums other than ``type``
    (e.g. ``half``, ``patch``, ``cut``) and those listed.
    """

    e: xr.Variable  #: <e>^S, dim comp
    R: xr.Variable  #: <R_gamma>, dims comp (i), shear (j)
    RS: xr.Variable  #: <R_S>, dims comp (i), shear (j)
    response: xr.Variable  #: the response inverted for g: R + RS (R if uncorrected)
    g: xr.Variable  #: gamma, dim shear


def shear_stats(
    sums: Mapping[str, xr.Variable], step: float, correct_selection: bool = True
) -> ShearStats:
    """<e>^S, <R_gamma>, <R_S> and gamma from sums (DESIGN.md section 1.3).

    Parameters
    ----------
    sums : mapping of str to xarray.Variable
        ``n`` and ``n_resp`` with dim ``type``, ``e_sel`` and ``e_resp`` with dims
        ``type, comp`` (labels in :data:`LABELS` order, as :func:`variables` gives
        them), any other dims broadcast.
    step : float
        Metacal step; Delta gamma = 2 step.
    correct_selection : bool
        Include the selection response R_S in the response inverted for gamma.

    Returns
    -------
    ShearStats
    """
    dg = 2.0 * step
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_sel = sums["e_sel"] / sums["n"]  # <e^noshear>^{S_t}: cut made with type t
        mean_resp = sums["e_resp"] / sums["n_resp"]  # <e^t>^S: noshear cut
        e = sel(mean_sel, type="noshear")
        R = (sel(mean_resp, type=PLUS) - sel(mean_resp, type=MINUS)) / dg
        RS = (sel(mean_sel, type=PLUS) - sel(mean_sel, type=MINUS)) / dg
        response = R + RS if correct_selection else R
        return ShearStats(e=e, R=R, RS=RS, response=response, g=solve2(response, e))


def solve2(A: xr.Variable, b: xr.Variable) -> xr.Variable:
    """Solve the 2x2 systems ``A x = b`` explicitly (NaN-safe, no LinAlgError).

    Parameters
    ----------
    A : xarray.Variable
        Dims ``comp`` (rows i) and ``shear`` (columns j), others broadcast.
    b : xarray.Variable
        Dim ``comp``.

    Returns
    -------
    xarray.Variable
        ``x`` with dim ``shear``.
    """
    return xr.apply_ufunc(
        _solve2_kernel,
        A,
        b,
        input_core_dims=[["comp", "shear"], ["comp"]],
        output_core_dims=[["shear"]],
    )


def _solve2_kernel(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cramer's rule on ``A [..., i, j]`` and ``b [..., i]`` (a gufunc of :func:`solve2`)."""
    a11, a12, a21, a22 = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        det = a11 * a22 - a12 * a21
        x1 = (a22 * b[..., 0] - a12 * b[..., 1]) / det
        x2 = (a11 * b[..., 1] - a21 * b[..., 0]) / det
    return np.stack([x1, x2], -1)


def occupied(sums: ShearSums) -> xr.Variable:
    """Patches holding objects (noshear cut, either half): dims ``patch, cut`` (bool)."""
    nobj = sel(variables(sums.dataset, ["nobj"])["nobj"], type="noshear")
    if "half" in nobj.dims:
        nobj = total(nobj, "half")
    return nobj > 0


def jackknife_shear(
    sums: ShearSums, correct_selection: bool = True
) -> tuple[ShearStats, ShearStats]:
    """Shear statistics of all the sums and of each leave-one-patch-out sum.

    The one leave-one-out computation behind estimates, paired m/c and responses.

    Parameters
    ----------
    sums : ShearSums
    correct_selection : bool
        Include the selection response R_S (see :func:`shear_stats`).

    Returns
    -------
    total : ShearStats
        From the sums over all patches (no ``patch`` dim).
    loo : ShearStats
        With dim ``patch``: entry ``k`` from the sums without patch ``k``.
    """
    tot, loo = leave_one_out(variables(sums.dataset, SHEAR_VARS))
    return (
        shear_stats(tot, sums.step, correct_selection),
        shear_stats(loo, sums.step, correct_selection),
    )


def jackknife_covariance(
    x: xr.Variable,
    y: xr.Variable | None = None,
    occupied: xr.Variable | None = None,
    dim: str = "patch",
) -> xr.Variable:
    """Jackknife covariance ``(K-1)/K sum_k (x_k - xbar)(y_k - ybar)`` over ``dim``.

    Parameters
    ----------
    x, y : xarray.Variable
        Leave-one-out samples along ``dim``; ``y`` defaults to ``x`` (the variance).
        Other dims broadcast (a ``y`` with other dims than ``x`` gives their outer
        product, such as a covariance matrix).
    occupied : xarray.Variable of bool, optional
        Which samples to use (others are left out, and do not count in K); default all.
    dim : str
        The jackknife dim.

    Returns
    -------
    xarray.Variable
        NaN where fewer than two samples are used.
    """
    if occupied is None:
        occupied = xr.Variable(dim, np.ones(x.sizes[dim], dtype=bool))
    args = (occupied, x) if y is None else (occupied, x, y)
    return xr.apply_ufunc(_jackknife_kernel, *args, input_core_dims=[[dim]] * len(args))


def _jackknife_kernel(use: np.ndarray, x: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
    """:func:`jackknife_covariance` over the last axis (a gufunc)."""
    k = use.sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):

        def deviation(v: np.ndarray) -> np.ndarray:  # x_k - xbar, 0 for the unused samples
            mean = np.where(use, v, 0.0).sum(axis=-1) / k
            return np.where(use, v - mean[..., None], 0.0)

        dx = deviation(x)
        dy = dx if y is None else deviation(y)
        cov = (k - 1) / k * (dx * dy).sum(axis=-1)
    return np.where(k >= 2, cov, np.nan)
