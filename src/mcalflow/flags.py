"""Named flag bits shared by inputs, metacal and estimators.

A failed measurement is a flagged row, never a missing row. Every bit has a name so
catalog users can decode it with :func:`flagstr`; the names follow ngmix/metadetect
where an equivalent exists (``NO_ATTEMPT``, ``CEN_SHIFT``, ``NONPOS_FLUX``, ...).

The values are plain ``int`` module constants so numba kernels can use them directly.
"""

from __future__ import annotations

import numpy as np

# --- estimator bits (ngmix names) -------------------------------------------------
NO_ATTEMPT = 1 << 0  #: measurement not attempted because of an upstream failure
CEN_SHIFT = 1 << 1  #: centroid moved too far from its starting point
NONPOS_FLUX = 1 << 2  #: weighted flux <= 0
NONPOS_SIZE = 1 << 3  #: T <= 0 or moment matrix not positive definite
LOW_DET = 1 << 4  #: determinant of the moment matrix too small
MAXIT = 1 << 5  #: iteration limit reached without convergence
NONPOS_VAR = 1 << 6  #: non-positive variance in the error estimate
FIT_FAILED = 1 << 7  #: maximum-likelihood fit did not converge or is singular
NO_GOOD_PIXELS = 1 << 8  #: no pixel with positive weight

# --- input and pipeline bits ----------------------------------------------------
BAD_IMAGE = 1 << 12  #: non-finite image pixels (NaN/inf) where weight > 0
BAD_WEIGHT = 1 << 13  #: non-finite or negative weight values
EMPTY_IMAGE = 1 << 14  #: image identically zero where weight > 0
BAD_PSF = 1 << 15  #: PSF image non-finite or with non-positive sum
CEN_OUTSIDE = 1 << 16  #: object centre outside the stamp
PSF_FAILURE = 1 << 17  #: PSF moments or reconvolution kernel could not be measured
METACAL_FAILURE = 1 << 18  #: metacal image operations failed
TOO_MANY_MASKED = 1 << 19  #: masked fraction above the configured maximum
BAD_NOISE = 1 << 20  #: supplied noise image non-finite
#: stamp or PSF layout disagrees with the stored pixels (box_size, start_row, PSF sizes)
#: so its pixels were not read, or the Jacobian is non-finite, singular or absurd
BAD_GEOMETRY = 1 << 21

FLAG_NAMES: dict[int, str] = {
    value: name
    for name, value in dict(globals()).items()
    if name.isupper() and isinstance(value, int) and name != "FLAG_NAMES"
}
FLAG_VALUES: dict[str, int] = {name: value for value, name in FLAG_NAMES.items()}

#: bits that mean the object could not be measured at all
INPUT_FLAGS = (
    BAD_IMAGE | BAD_WEIGHT | EMPTY_IMAGE | BAD_PSF | CEN_OUTSIDE | NO_GOOD_PIXELS | BAD_NOISE
    | BAD_GEOMETRY
)


def flagstr(flags: int) -> str:
    """Names of the bits set in ``flags`` joined by ``|`` (``""`` for 0).

    Parameters
    ----------
    flags : int
        A flag value from any catalog ``flags`` column.

    Returns
    -------
    str
        For example ``"NO_ATTEMPT|BAD_PSF"``; unknown bits appear as ``BIT<n>``.
    """
    flags = int(flags)
    names = []
    for bit in range(63):
        value = 1 << bit
        if flags & value:
            names.append(FLAG_NAMES.get(value, f"BIT{bit}"))
    return "|".join(names)


def flag_counts(flags: np.ndarray) -> dict[str, int]:
    """Number of objects with each named bit set.

    Parameters
    ----------
    flags : numpy.ndarray
        Integer flag column.

    Returns
    -------
    dict
        ``{name: count}`` for the bits that occur at least once.
    """
    flags = np.asarray(flags, dtype=np.int64)
    out = {}
    for value, name in sorted(FLAG_NAMES.items()):
        n = int(np.count_nonzero(flags & value))
        if n:
            out[name] = n
    return out
