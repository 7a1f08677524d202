"""Shear estimates from ShearSums alone (DESIGN.md section 1.3), with jackknife errors.

    <R_gamma>_ij = (<e_i^{jp}>^S - <e_i^{jm}>^S) / (2 step)
    <R_S>_ij     = (<e_i>^{S_jp} - <e_i>^{S_jm}) / (2 step)
    gamma        = (<R_gamma> + <R_S>)^{-1} <e>^S

Jackknife: the leave-one-out sums are ``total - patch_k``; only patches holding
objects (for that cut, in either half) are resampled, with the standard factor
``(K - 1) / K``. Everything costs O(patches), never O(objects).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mcalflow.config import TYPES

_IDX = {t: i for i, t in enumerate(TYPES)}
_PAIRS = (("1p", "1m"), ("2p", "2m"))  # shear component j -> (plus, minus) types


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
    """Total over patches ``[half, ...]`` and leave-one-out sums ``[half, patch, ...]``."""
    tot = arr.sum(axis=1)
    return tot, tot[:, None] - arr


def shear_from_sums(n, e_sel, n_resp, e_resp, step: float, correct_selection: bool = True):
    """Mean shape, responses and shear from sums with a trailing ``type`` (and comp) axis.

    Parameters
    ----------
    n, n_resp : ndarray [..., type]
    e_sel, e_resp : ndarray [..., type, comp]
    step : float
        Metacal step; Delta gamma = 2 step.
    correct_selection : bool
        Include the selection response R_S.

    Returns
    -------
    Shear
    """
    dg = 2.0 * step
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_sel = e_sel / n[..., None]
        mean_resp = e_resp / n_resp[..., None]
    e = mean_sel[..., _IDX["noshear"], :]
    # [..., i, j]: column j from the j-th pair of types
    R = np.stack(
        [(mean_resp[..., _IDX[p], :] - mean_resp[..., _IDX[m], :]) / dg for p, m in _PAIRS], -1
    )
    RS = np.stack(
        [(mean_sel[..., _IDX[p], :] - mean_sel[..., _IDX[m], :]) / dg for p, m in _PAIRS], -1
    )
    A = R + RS if correct_selection else R
    return Shear(e=e, R=R, RS=RS, g=solve2(A, e))


def solve2(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve stacked 2x2 systems ``A x = b`` explicitly (NaN-safe, no LinAlgError)."""
    a11, a12, a21, a22 = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        det = a11 * a22 - a12 * a21
        x1 = (a22 * b[..., 0] - a12 * b[..., 1]) / det
        x2 = (a11 * b[..., 1] - a21 * b[..., 0]) / det
    return np.stack([x1, x2], -1)


def jackknife_cov(samples: np.ndarray) -> np.ndarray:
    """Jackknife covariance ``(K-1)/K sum_k (x_k - xbar)(x_k - xbar)^T`` of ``[K, p]``."""
    samples = np.asarray(samples, dtype=np.float64)
    k = samples.shape[0]
    if k < 2:
        return np.full((samples.shape[1], samples.shape[1]), np.nan)
    d = samples - samples.mean(axis=0)
    return (k - 1) / k * d.T @ d


def occupied_patches(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """``[patch, cut]`` mask of patches holding objects (noshear type, any half)."""
    return arrays["nobj"][..., _IDX["noshear"]].sum(axis=0) > 0


def _shear_parts(arrays, step, correct_selection):
    parts = {}
    for v in ("n", "e_sel", "n_resp", "e_resp"):
        parts[v] = leave_one_out(arrays[v])
    total = shear_from_sums(
        *(parts[v][0] for v in ("n", "e_sel", "n_resp", "e_resp")), step, correct_selection
    )
    loo = shear_from_sums(
        *(parts[v][1] for v in ("n", "e_sel", "n_resp", "e_resp")), step, correct_selection
    )
    return total, loo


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
    arr = sum_arrays(sums)
    total, loo = _shear_parts(arr, sums.step, correct_selection)
    occ = occupied_patches(arr)
    halves = list(sums.dataset["half"].values) if sums.has_half else [None]
    ns = _IDX["noshear"]
    rows, index = [], []
    for h, half in enumerate(halves):
        for c, cut in enumerate(sums.cuts):
            n = arr["n"][h, :, c, ns].sum()
            w2 = arr["w2"][h, :, c, ns].sum()
            ee = arr["ee_sel"][h, :, c, ns].sum(axis=0)
            e = total.e[h, c]
            with np.errstate(divide="ignore", invalid="ignore"):
                var_e = ee / n - e**2
                row = {
                    "N": int(arr["nobj"][h, :, c, ns].sum()),
                    "sum_w": n,
                    "n_eff": n**2 / w2,
                    "sigma_e": float(np.sqrt(var_e.mean())),
                    "e1": e[0],
                    "e2": e[1],
                }
            for i in range(2):
                for j in range(2):
                    row[f"R{i + 1}{j + 1}"] = total.R[h, c, i, j]
            if correct_selection:
                for i in range(2):
                    for j in range(2):
                        row[f"RS{i + 1}{j + 1}"] = total.RS[h, c, i, j]
            cov = jackknife_cov(loo.g[h, occ[:, c], c])
            row.update(
                g1=total.g[h, c, 0],
                g2=total.g[h, c, 1],
                g1_err=np.sqrt(cov[0, 0]),
                g2_err=np.sqrt(cov[1, 1]),
                cov_g12=cov[0, 1],
                npatch=int(occ[:, c].sum()),
            )
            rows.append(row)
            index.append(cut if half is None else (str(half), cut))
    names = ["cut"] if halves == [None] else ["half", "cut"]
    idx = (
        pd.Index(index, name="cut")
        if halves == [None]
        else pd.MultiIndex.from_tuples(index, names=names)
    )
    return pd.DataFrame(rows, index=idx)


def format_table(table: pd.DataFrame, columns=None) -> str:
    """Printable string of an estimate (or m/c) table, in scientific notation."""
    cols = list(table.columns) if columns is None else list(columns)

    def fmt(x):
        if isinstance(x, int | np.integer):
            return f"{x:d}"
        return f"{x: .4e}"

    return table[cols].to_string(formatters={c: fmt for c in cols})
