"""The registries of the three pluggable families: reconvolution kernels, estimators and
metacal engines.

Each family is one :class:`Registry`: the names it accepts, a one-line summary of each,
and where its implementation lives (``"module:attribute"``, imported on first use, so
that reading the names imports neither numba nor GalSim). Config validation
(:class:`~mcalflow.config.MetacalConfig`), the command-line choices and the dispatch to
the implementation all read the same registry; adding a kernel, estimator or engine is
one entry here plus its implementation.

The implementations of a family share one call contract:

- kernels: ``build(psf, jacobian, psf_row0, psf_col0, T, dilation, grow, flags)`` returns
  ``(sigma, image)`` (:func:`mcalflow.metacal.kernels.make_kernels` documents it);
- estimators: ``(image, weight, jacobian, row0, col0, kernel_moments, wmom_fwhm, start)``
  returns the result dict of :mod:`mcalflow.measure`; ``start`` (a result on a nearby
  image, or None) may be ignored (:func:`mcalflow.measure.dispatch.run_estimator`);
- engines: :class:`mcalflow.metacal.engine.Engine`.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from mcalflow.errors import McalflowValueError


@dataclass(frozen=True)
class Entry:
    """One member of a family.

    Attributes
    ----------
    name : str
        The name configs and the command line use.
    target : str
        ``"module:attribute"`` of the implementation (imported by :meth:`load`).
    summary : str
        One line for ``--help`` and error messages.
    """

    name: str
    target: str
    summary: str

    def load(self) -> Any:
        """The implementation (imports its module on first use)."""
        module, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module), attr)


class Registry(Mapping[str, Entry]):
    """The members of one family, in a fixed order: a read-only mapping name -> Entry.

    Iterating, ``in`` and ``len`` see the names, so a registry stands wherever a tuple
    of names did (``pytest.mark.parametrize``, ``choices=``).

    Parameters
    ----------
    family : str
        Singular noun used in messages (``"unknown kernel"``).
    entries : iterable of Entry
    """

    def __init__(self, family: str, entries: tuple[Entry, ...]) -> None:
        self.family = family
        self._entries = {e.name: e for e in entries}

    def __getitem__(self, name: str) -> Entry:
        return self._entries[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.family!r}, {list(self._entries)})"

    @property
    def names(self) -> tuple[str, ...]:
        """The accepted names, in registry order."""
        return tuple(self._entries)

    def check(self, name: object) -> None:
        """Raise :class:`~mcalflow.errors.McalflowValueError` unless ``name`` is a member.

        Raises
        ------
        McalflowValueError
            ``"unknown <family>"``, carrying the value and the allowed names.
        """
        if not isinstance(name, str) or name not in self._entries:
            raise McalflowValueError(f"unknown {self.family}", name, list(self._entries))

    def load(self, name: str) -> Any:
        """The implementation of ``name`` (validated first, see :meth:`check`)."""
        self.check(name)
        return self._entries[name].load()

    def help(self) -> str:
        """``"name: summary; ..."`` for command-line help."""
        return "; ".join(f"{e.name}: {e.summary}" for e in self._entries.values())


#: reconvolution kernels (DESIGN.md section 1.1)
KERNELS = Registry("kernel", (
    Entry("fitgauss", "mcalflow.metacal.kernels:fitgauss_kernel",
          "round Gaussian from the PSF's adaptive moments, dilated to cover its major axis"),
    Entry("symmetrize", "mcalflow.metacal.kernels:symmetrize_kernel",
          "the PSF averaged over rotations (12-fold), dilated as fitgauss"),
    Entry("gauss", "mcalflow.metacal.kernels:gauss_kernel",
          "round Gaussian whose transform stays below the PSF's above 1e-2 of its peak"),
))

#: shape estimators (DESIGN.md section 1.2)
ESTIMATORS = Registry("estimator", (
    Entry("am", "mcalflow.measure.dispatch:measure_am",
          "adaptive moments, no PSF correction (the paper's default)"),
    Entry("wmom", "mcalflow.measure.dispatch:measure_wmom",
          "moments with a fixed round Gaussian weight"),
    Entry("gauss", "mcalflow.measure.dispatch:measure_gauss",
          "maximum-likelihood Gaussian convolved with the kernel's Gaussian fit"),
))

#: metacal image engines (the contract: :class:`mcalflow.metacal.engine.Engine`)
ENGINES = Registry("engine", (
    Entry("galsim", "mcalflow.metacal.engine_galsim:metacal_galsim",
          "GalSim InterpolatedImage per object (the slow reference)"),
    Entry("fourier", "mcalflow.metacal.engine_fourier:metacal_fourier",
          "batched FFTs and a numba k-space gather (the default)"),
))
