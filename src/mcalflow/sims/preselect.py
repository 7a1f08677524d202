"""Preselection on the measured S/N of the reference member (paper section 5)."""

from __future__ import annotations

import numpy as np

from mcalflow.measure import admom


def measured_s2n(image, weight, jacobian, row0, col0) -> tuple[np.ndarray, np.ndarray]:
    """Adaptive-moments model S/N and flags of a batch (``mcalflow.measure.admom``)."""
    res = admom(image, weight, jacobian, row0, col0)
    return np.asarray(res["s2n"], dtype=float), np.asarray(res["flags"])


def preselect_mask(s2n: np.ndarray, flags: np.ndarray, threshold: float | None) -> np.ndarray:
    """Objects kept: a successful measurement with S/N above ``threshold``."""
    if threshold is None:
        return np.ones(len(s2n), dtype=bool)
    return (flags == 0) & np.isfinite(s2n) & (s2n > threshold)
