"""Exceptions raised by the input/output layer."""

from __future__ import annotations


class InputError(ValueError):
    """An input file or store is unusable; the message names the file and the problem."""


class MEDSError(InputError):
    """A MEDS file is malformed, truncated, unreadable or lacks a required extension, or
    its ``object_data`` (``box_size``, ``start_row``, PSF sizes, Jacobians) disagrees
    with its pixels for most objects."""


class ZarrStoreError(InputError):
    """A Zarr stamp store is missing or lacks a required variable."""
