"""Deterministic jackknife patches.

Real skies: K compact, roughly equal-area regions from k-means on unit vectors.
The centres are fitted once (:func:`fit_patch_centers`) on a subsample chosen by a
hash of each object's coordinates (:func:`sample_positions`, not by row position),
sorted by that hash, with
k-means++ seeded from a fixed seed, so the centres depend only on the *set* of
positions, never on row order or partitioning. Objects are then assigned to the
nearest centre (:func:`assign_patches`), a pure per-row function that every Dask
partition applies with the same centres.

Simulations: :func:`patches_from_groups` maps a group index (all members of a
paired/rotated galaxy share it) to ``group % K`` or to a hash-mixed patch.
"""

from __future__ import annotations

import numpy as np

_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser: a fast, well-mixing hash of 64-bit integers."""
    z = np.asarray(x).astype(np.uint64, copy=True)
    with np.errstate(over="ignore"):
        z += np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return z & _MASK64


def radec_to_xyz(ra, dec) -> np.ndarray:
    """Unit vectors ``(N, 3)`` from ra, dec in degrees."""
    ra = np.radians(np.asarray(ra, dtype=np.float64))
    dec = np.radians(np.asarray(dec, dtype=np.float64))
    cd = np.cos(dec)
    return np.column_stack([cd * np.cos(ra), cd * np.sin(ra), np.sin(dec)])


def _position_hash(ra, dec) -> np.ndarray:
    # hash of the float bits: a function of the position alone
    bits_ra = np.ascontiguousarray(ra, dtype=np.float64).view(np.uint64)
    bits_dec = np.ascontiguousarray(dec, dtype=np.float64).view(np.uint64)
    return splitmix64(splitmix64(bits_ra) ^ bits_dec)


def sample_positions(ra, dec, max_sample: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """The ``max_sample`` finite positions with the smallest coordinate hash.

    A function of the set of positions only. For a partitioned catalog, take this
    sample in every partition, concatenate, and fit: the result is the same as
    fitting the whole catalog (the global sample is contained in the union).
    """
    ra = np.asarray(ra, dtype=np.float64)
    dec = np.asarray(dec, dtype=np.float64)
    ok = np.isfinite(ra) & np.isfinite(dec)
    ra, dec = ra[ok], dec[ok]
    order = np.lexsort((dec, ra, _position_hash(ra, dec)))[:max_sample]  # ties: position
    return ra[order], dec[order]


def fit_patch_centers(
    ra, dec, npatch: int, max_sample: int = 200_000, niter: int = 50, seed: int = 0
) -> np.ndarray:
    """Fit ``npatch`` k-means centres (unit vectors) to sky positions, deterministically.

    Parameters
    ----------
    ra, dec : array_like
        Positions in degrees (non-finite ones are ignored).
    npatch : int
        Number of patches K.
    max_sample : int
        At most this many positions are used: those with the smallest coordinate
        hash, so the choice does not depend on row order.
    niter : int
        Maximum Lloyd iterations (stops early when assignments no longer change).
    seed : int
        Seed of the k-means++ initialisation.

    Returns
    -------
    ndarray (npatch, 3)
        Unit-vector centres, ordered by declination then right ascension so patch
        numbers are stable.
    """
    xyz = radec_to_xyz(*sample_positions(ra, dec, max_sample))
    if len(xyz) < npatch:
        raise ValueError(f"need at least npatch={npatch} positions (got {len(xyz)})")
    centers = _kmeanspp(xyz, npatch, np.random.default_rng(seed))
    labels = None
    for _ in range(niter):
        new = _kdtree(centers).query(xyz)[1]
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        sums = np.zeros_like(centers)
        np.add.at(sums, labels, xyz)
        norm = np.linalg.norm(sums, axis=1)
        empty = norm == 0
        centers[~empty] = sums[~empty] / norm[~empty, None]
        if empty.any():  # re-seed empty clusters at the points farthest from a centre
            dist = _kdtree(centers[~empty]).query(xyz)[0]
            centers[empty] = xyz[np.argsort(-dist, kind="stable")[: empty.sum()]]
    c_dec = np.arcsin(np.clip(centers[:, 2], -1, 1))
    c_ra = np.arctan2(centers[:, 1], centers[:, 0]) % (2 * np.pi)
    return centers[np.lexsort((c_ra, np.round(c_dec, 12)))]


def _kmeanspp(xyz: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centers = np.empty((k, 3))
    centers[0] = xyz[rng.integers(len(xyz))]
    d2 = np.sum((xyz - centers[0]) ** 2, axis=1)
    for i in range(1, k):
        total = d2.sum()
        j = rng.integers(len(xyz)) if total == 0 else rng.choice(len(xyz), p=d2 / total)
        centers[i] = xyz[j]
        d2 = np.minimum(d2, np.sum((xyz - centers[i]) ** 2, axis=1))
    return centers


def assign_patches(ra, dec, centers: np.ndarray) -> np.ndarray:
    """Patch index (nearest centre) of each position; -1 for non-finite positions."""
    ra = np.asarray(ra, dtype=np.float64)
    dec = np.asarray(dec, dtype=np.float64)
    out = np.full(ra.shape, -1, dtype=np.int64)
    ok = np.isfinite(ra) & np.isfinite(dec)
    if ok.any():
        out[ok] = _kdtree(np.asarray(centers)).query(radec_to_xyz(ra[ok], dec[ok]))[1]
    return out


def patches_from_groups(group, npatch: int, method: str = "hash") -> np.ndarray:
    """Deterministic patch of each simulation group (galaxy pair/ring index).

    Parameters
    ----------
    group : array_like of int
        Group index; all members of a noise-cancelling set must share it.
    npatch : int
        Number of patches K.
    method : {"hash", "mod"}
        ``"mod"``: ``group % K`` (exactly balanced for consecutive groups);
        ``"hash"``: ``splitmix64(group) % K`` (breaks any periodicity in the ids).
    """
    if npatch < 1:
        raise ValueError(f"npatch must be >= 1 (got {npatch})")
    g = np.asarray(group).astype(np.int64)
    if method == "mod":
        return np.mod(g, npatch)
    if method == "hash":
        return (splitmix64(g.view(np.uint64)) % np.uint64(npatch)).astype(np.int64)
    raise ValueError(f"unknown method {method!r}; allowed ['hash', 'mod']")


def _kdtree(points: np.ndarray):
    """scipy's cKDTree of ``points``; scipy.spatial is imported on first use, since it
    costs ~0.4 s of CPU in every worker that only sums patches it is given."""
    from scipy.spatial import cKDTree

    return cKDTree(points)
