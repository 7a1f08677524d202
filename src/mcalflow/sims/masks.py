"""Missing data: a bad pixel or a bad column per affected stamp (paper section 7.2.3).

Masked pixels get ``bmask`` bit :data:`BAD_BIT`, weight 0 and the value
:data:`BAD_VALUE`, so using them unreplaced is visibly wrong. With ``rotate`` the
mask is completed by its own 90-degree rotation about the stamp centre (a bad
column gains the matching bad row), the compensating pattern of section 7.2.3 that
makes the missing data isotropic on average.
"""

from __future__ import annotations

import numpy as np

BAD_BIT = 1
BAD_VALUE = 1.0e9
KINDS = ("none", "pixel", "column")


def draw_mask(rng: np.random.Generator, shape: tuple[int, int], fraction: float,
              rotate: bool = False) -> tuple[str, np.ndarray]:
    """A mask kind and boolean mask for one stamp.

    Always uses the same number of deviates, so objects are unaffected by changing
    ``fraction``. The bad pixel or column lies within the central half of the stamp,
    where it overlaps the galaxy.
    """
    ny, nx = shape
    u, ukind = rng.random(2)
    row = int(rng.integers(ny // 4, ny - ny // 4))
    col = int(rng.integers(nx // 4, nx - nx // 4))
    mask = np.zeros(shape, dtype=bool)
    if u >= fraction:
        return "none", mask
    kind = "pixel" if ukind < 0.5 else "column"
    if kind == "pixel":
        mask[row, col] = True
    else:
        mask[:, col] = True
    if rotate:
        mask |= np.rot90(mask)
    return kind, mask


def apply_mask(image: np.ndarray, weight: np.ndarray, mask: np.ndarray):
    """Corrupt masked pixels; returns ``(image, weight, bmask)`` copies."""
    image = np.where(mask, BAD_VALUE, image)
    weight = np.where(mask, 0.0, weight)
    return image, weight, mask.astype(np.int32) * BAD_BIT
