"""Synthetic metacal catalogs and sums with a known response (no images involved).

:func:`synthetic_catalog` draws, per object:

- intrinsic shape ``e0`` and a per-object 2x2 response ``R_i`` (diagonal ``r_i``
  varying from object to object, small random off-diagonal terms);
- observed noshear shape ``e = e0 + R_i g`` for the true shear ``g``;
- metacal types ``e^t = e + R_i delta_t`` with ``delta_{1p} = (+step, 0)`` etc.
  (noise-free, so the per-object response is exact);
- ``s2n_t = s0 (1 - a |e^t|^2)``: S/N falls with |e|, so a cut on S/N selects against
  shapes aligned with the shear and only the selection response R_S corrects it;
- optional stratification: each galaxy is drawn with ``ns2n`` S/N amplitudes on a
  regular grid, which removes most of the noise of objects crossing a hard cut;
- optional ``nring > 1``: each galaxy comes in ``nring`` orientations (``nring=2``:
  the pair ``(e0, -e0)``) with the same ``R_i`` and ``s0``, cancelling shape noise.

:func:`synthetic_sums` and :func:`paired_synthetic_sums` sum such catalogs;
:func:`brute_force_shear` computes the estimator of DESIGN.md section 1.3 straight from
the rows, the reference the sums-based estimates are tested against.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from mcalflow.config import TYPE_SHEARS, TYPES
from mcalflow.stats.sums import ShearSums

#: shear component j -> its (plus, minus) metacal types
_PAIRS = (("1p", "1m"), ("2p", "2m"))


def synthetic_catalog(
    n: int,
    g: tuple[float, float] = (0.02, -0.01),
    step: float = 0.01,
    seed: int = 0,
    npatch: int = 10,
    nring: int = 1,
    ns2n: int = 1,
    sigma_e: float = 0.25,
    s2n_slope: float = 1.5,
    nan_fraction: float = 0.0,
) -> dict[str, np.ndarray]:
    """A dict-of-arrays catalog in the mcalflow schema (the columns stats needs).

    Parameters
    ----------
    n : int
        Number of objects (rounded up to a multiple of ``nring``).
    g : (float, float)
        True shear.
    step : float
        Metacal step.
    seed : int
        Random seed.
    npatch : int
        Objects are assigned patches ``0..npatch-1`` at random (pairs share one).
    nring : int
        Draw each galaxy in ``nring`` orientations rotated by ``180 k / nring`` degrees
        (2: the 90-degree pair), sharing everything else, to cancel shape noise.
    ns2n : int
        Give each galaxy (and orientation) ``ns2n`` S/N amplitudes ``s0`` on a regular
        grid with a random offset (stratified sampling of the selection variable).
    sigma_e : float
        Per-component intrinsic shape dispersion (truncated at |e0| < 0.8).
    s2n_slope : float
        ``a`` in ``s2n = s0 (1 - a |e|^2)``.
    nan_fraction : float
        Fraction of objects whose sheared shapes are NaN on one random type.
    """
    rng = np.random.default_rng(seed)
    m = -(-n // (nring * ns2n))  # independent galaxies
    e0 = rng.normal(0.0, sigma_e, size=(m, 2))
    big = np.hypot(e0[:, 0], e0[:, 1]) > 0.6
    e0[big] *= 0.6 / np.hypot(e0[big, 0], e0[big, 1])[:, None]
    gal = {
        "r": rng.uniform(0.3, 0.8, size=m),
        "off": rng.normal(0.0, 0.02, size=(m, 2)),
        "s0": rng.uniform(5.0, 40.0, size=m),
        "t0": rng.lognormal(0.0, 0.5, size=m),
        "patch": rng.integers(0, npatch, size=m),
        "e0": e0,
    }
    if ns2n > 1:  # regular grid in s0 with a random offset per galaxy
        k = np.arange(ns2n)[:, None]
        s0 = (5.0 + 35.0 * (k + rng.random(m)[None, :]) / ns2n).ravel()
        gal = {key: np.concatenate([x] * ns2n) for key, x in gal.items()}
        gal["s0"] = s0
    if nring > 1:  # spin-2 rotations e -> e exp(2 i theta), theta = 180 k / nring deg
        ang = 2.0 * np.pi * np.arange(nring) / nring
        z = (gal["e0"][:, 0] + 1j * gal["e0"][:, 1])[None, :] * np.exp(1j * ang)[:, None]
        gal = {key: np.concatenate([x] * nring) for key, x in gal.items()}
        gal["e0"] = np.column_stack([z.real.ravel(), z.imag.ravel()])
    e0, r, off, s0, t0, patch = (gal[k] for k in ("e0", "r", "off", "s0", "t0", "patch"))
    R = np.zeros((len(r), 2, 2))
    R[:, 0, 0] = R[:, 1, 1] = r
    R[:, 0, 1], R[:, 1, 0] = off[:, 0], off[:, 1]
    e = e0 + np.einsum("nij,j->ni", R, np.asarray(g, dtype=np.float64))
    cat: dict[str, np.ndarray] = {
        "id": np.arange(len(r), dtype=np.int64),
        "patch": patch.astype(np.int64),
        "psf_T": np.full(len(r), 0.5),
        "mfrac": np.zeros(len(r)),
    }
    for t in TYPES:
        delta = step * np.asarray(TYPE_SHEARS[t])
        et = e + np.einsum("nij,j->ni", R, delta)
        cat[f"e1_{t}"] = et[:, 0]
        cat[f"e2_{t}"] = et[:, 1]
        cat[f"s2n_{t}"] = s0 * (1.0 - s2n_slope * (et[:, 0] ** 2 + et[:, 1] ** 2))
        cat[f"T_ratio_{t}"] = t0
        cat[f"T_{t}"] = t0 * 0.5
        cat[f"flux_{t}"] = s0
        cat[f"flags_{t}"] = np.zeros(len(r), dtype=np.int64)
    if nan_fraction > 0:
        bad = rng.random(len(r)) < nan_fraction
        which = rng.integers(1, len(TYPES), size=len(r))
        for k, t in enumerate(TYPES[1:], start=1):
            sel = bad & (which == k)
            cat[f"e1_{t}"][sel] = np.nan
            cat[f"flags_{t}"][sel] = 1
    return cat


def synthetic_sums(
    cuts: str | Sequence[str],
    n: int = 10_000,
    g: tuple[float, float] = (0.02, -0.01),
    seed: int = 0,
    npatch: int = 10,
    half: str | None = None,
    step: float = 0.01,
    **catalog,
) -> ShearSums:
    """The ShearSums of a :func:`synthetic_catalog` over its patches.

    Parameters
    ----------
    cuts : str or sequence of str
        Cut expressions (``"all"`` for no cut).
    n, g, seed, npatch, step
        As :func:`synthetic_catalog`; the patch coordinate is ``0..npatch-1``.
    half : {"plus", "minus"}, optional
        The half of a paired design these sums are.
    **catalog
        Other :func:`synthetic_catalog` arguments (``nring``, ``ns2n``, ...).

    Returns
    -------
    ShearSums
    """
    cat = synthetic_catalog(n, g=g, step=step, seed=seed, npatch=npatch, **catalog)
    return ShearSums.from_table(cat, cuts, patch="patch", step=step, half=half, npatch=npatch)


def paired_synthetic_sums(
    cuts: str | Sequence[str],
    g_plus: tuple[float, float] = (0.02, 0.0),
    g_minus: tuple[float, float] | None = None,
    n: int = 10_000,
    seed: int = 0,
    npatch: int = 10,
    **catalog,
) -> ShearSums:
    """Sums of a paired design: the same galaxies sheared by ``g_plus`` and ``g_minus``.

    Parameters
    ----------
    cuts : str or sequence of str
    g_plus : (float, float)
        Shear of the ``plus`` half.
    g_minus : (float, float), optional
        Shear of the ``minus`` half (default ``-g_plus``; give another to inject a bias).
    n, seed, npatch
        As :func:`synthetic_catalog` (one seed: the halves share every draw).
    **catalog
        Other :func:`synthetic_sums` / :func:`synthetic_catalog` arguments.

    Returns
    -------
    ShearSums
        With a ``half`` dimension.
    """
    g_minus = tuple(-np.asarray(g_plus)) if g_minus is None else g_minus
    kw = dict(n=n, seed=seed, npatch=npatch, **catalog)
    return (synthetic_sums(cuts, g=g_plus, half="plus", **kw)
            + synthetic_sums(cuts, g=g_minus, half="minus", **kw))


class BruteForceShear(NamedTuple):
    """:func:`brute_force_shear`: the estimator's pieces, computed row by row."""

    #: ndarray (2,): ``<e>^S``, the mean noshear shape of the selected objects
    e: np.ndarray
    #: ndarray (2, 2): ``<R_gamma>_ij``, shear response of the noshear selection
    R_gamma: np.ndarray
    #: ndarray (2, 2): ``<R_S>_ij``, selection response (0 without a selection)
    R_S: np.ndarray
    #: ndarray (2,): ``(<R_gamma> + <R_S>)^-1 <e>^S``
    g: np.ndarray

    @property
    def R(self) -> np.ndarray:
        """ndarray (2, 2): the total response ``<R_gamma> + <R_S>``."""
        return self.R_gamma + self.R_S


def brute_force_shear(
    cat: Mapping[str, np.ndarray],
    s2n_min: float | None = None,
    rows: np.ndarray | None = None,
    step: float = 0.01,
) -> BruteForceShear:
    """``<e>``, ``R_gamma``, ``R_S`` and the shear from catalog rows (unit weights).

    The formulas of DESIGN.md section 1.3, with the selection ``s2n > s2n_min``
    re-evaluated with each type's own S/N; nothing is summed by patch, cut or type
    first, so it checks :class:`~mcalflow.stats.ShearSums` and its estimates.

    Parameters
    ----------
    cat : mapping
        Columns ``e1_{t}``, ``e2_{t}`` for every type ``t`` (and ``s2n_{t}`` with
        ``s2n_min``): a dict of arrays, a pyarrow Table, a DataFrame. Shapes must be
        finite on the rows used.
    s2n_min : float, optional
        The cut ``s2n > s2n_min``; None selects every row (then ``R_S = 0``).
    rows : ndarray of bool, optional
        Rows to use at all (e.g. all but one jackknife patch).
    step : float
        Metacal shear step (``Delta gamma = 2 step``).

    Returns
    -------
    BruteForceShear
    """
    def col(name: str) -> np.ndarray:
        return np.asarray(cat[name])

    n = len(col("e1_noshear"))
    rows = np.ones(n, bool) if rows is None else np.asarray(rows, bool)

    def sel(t: str) -> np.ndarray:
        return rows if s2n_min is None else rows & (col(f"s2n_{t}") > s2n_min)

    def mean(t: str, mask: np.ndarray) -> np.ndarray:
        return np.array([col(f"e1_{t}")[mask].mean(), col(f"e2_{t}")[mask].mean()])

    e = mean("noshear", sel("noshear"))
    R = np.column_stack(
        [(mean(p, sel("noshear")) - mean(m, sel("noshear"))) / (2 * step) for p, m in _PAIRS])
    RS = np.column_stack(
        [(mean("noshear", sel(p)) - mean("noshear", sel(m))) / (2 * step) for p, m in _PAIRS])
    return BruteForceShear(e, R, RS, np.linalg.solve(R + RS, e))
