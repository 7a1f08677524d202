"""Lazy package attributes (PEP 562), so importing a package does not import its heavy
modules until a name from them is used."""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_getattr(package: str, where: dict[str, str]) -> Callable[[str], object]:
    """A module ``__getattr__`` that imports ``where[name]`` on first use of ``name``.

    Parameters
    ----------
    package : str
        The package's ``__name__`` (for the error message).
    where : dict
        ``{attribute name: module that defines it}``.
    """

    def __getattr__(name: str):
        if name in where:
            return getattr(importlib.import_module(where[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
