"""Synthetic metacal catalogs with a known response and a shape-dependent selection.

Used by tests and benchmarks of the statistics (no images involved). Per object:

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
"""

from __future__ import annotations

import numpy as np

from mcalflow.config import TYPE_SHEARS, TYPES


def synthetic_catalog(
    n: int,
    g=(0.02, -0.01),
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
