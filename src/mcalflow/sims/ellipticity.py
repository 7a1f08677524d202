"""Intrinsic ellipticity distribution and shear addition.

Ellipticities here are of the reduced-shear kind, ``|e| = (1 - q) / (1 + q)``, so an
intrinsic shape is ``galsim.Shear(g1=e1, g2=e2)``. The distribution is the paper's

    P(e1, e2) ~ (1 - e^2)^2 exp(-e^2 / 2 sigma^2),   |e| < 1,

read, as for the Bernstein & Armstrong (2014) prior it follows, as a density in the
(e1, e2) plane; the density of the modulus therefore carries an extra factor ``e``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_GRID = 20001  # inverse-CDF table resolution; error << 1e-6 in e


def pe_modulus_density(e: np.ndarray, sigma: float) -> np.ndarray:
    """Unnormalised density of ``|e|`` (2-D density times ``2 pi e``)."""
    e = np.asarray(e, dtype=float)
    out = e * (1 - e**2) ** 2 * np.exp(-(e**2) / (2 * sigma**2))
    return np.where((e >= 0) & (e < 1), out, 0.0)


@lru_cache(maxsize=16)
def _cdf_table(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    grid = np.linspace(0.0, 1.0, _GRID)
    pdf = pe_modulus_density(grid, sigma)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (pdf[1:] + pdf[:-1]) * np.diff(grid))])
    return grid, cdf / cdf[-1]


def pe_modulus_cdf(e, sigma: float) -> np.ndarray:
    """Normalised CDF of ``|e|`` under P(e) (trapezoid table, for KS tests)."""
    grid, cdf = _cdf_table(float(sigma))
    return np.interp(np.asarray(e, dtype=float), grid, cdf)


def sample_modulus(u, sigma: float) -> np.ndarray:
    """``|e|`` by inverse CDF of uniform deviates ``u`` in [0, 1)."""
    grid, cdf = _cdf_table(float(sigma))
    return np.interp(np.asarray(u, dtype=float), cdf, grid)


def sample_e(rng: np.random.Generator, sigma: float, size=None) -> tuple[np.ndarray, np.ndarray]:
    """Draw (e1, e2) from P(e) with a uniform position angle."""
    mod = sample_modulus(rng.random(size), sigma)
    theta = rng.uniform(0.0, np.pi, size)
    return mod * np.cos(2 * theta), mod * np.sin(2 * theta)


def add_shear_g(e, g):
    """Shear a reduced-shear ellipticity: ``(e + g) / (1 + conj(g) e)``.

    Seitz & Schneider (1997) for ``|g| < 1``; ``e`` and ``g`` complex arrays.
    """
    e = np.asarray(e, dtype=complex)
    g = np.asarray(g, dtype=complex)
    return (e + g) / (1 + np.conj(g) * e)


def add_shear_distortion(chi, g):
    """Shear a distortion ``chi = (1 - q^2) / (1 + q^2)`` by reduced shear ``g``.

    The distortion transformation of Seitz & Schneider (1997):
    ``chi' = (chi + 2 g + g^2 conj(chi)) / (1 + |g|^2 + 2 Re(g conj(chi)))``.
    """
    chi = np.asarray(chi, dtype=complex)
    g = np.asarray(g, dtype=complex)
    num = chi + 2 * g + g**2 * np.conj(chi)
    den = 1 + np.abs(g) ** 2 + 2 * np.real(g * np.conj(chi))
    return num / den


def g_to_distortion(e):
    """Reduced-shear ellipticity to distortion: ``2 e / (1 + |e|^2)``."""
    e = np.asarray(e, dtype=complex)
    return 2 * e / (1 + np.abs(e) ** 2)
