"""Exceptions raised by the input/output layer."""

from __future__ import annotations


class InputError(ValueError):
    """An input file or store is unusable; the message names the file and the problem."""


class MEDSError(InputError):
    """A MEDS file is missing, malformed, truncated or lacks a required extension."""


class ZarrStoreError(InputError):
    """A Zarr stamp store is missing or lacks a required variable."""
