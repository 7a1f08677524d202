"""Cheap content fingerprints of inputs, so a resumed run never mixes two versions of a file.

A fingerprint is the size, the modification time and a hash of the bytes that change
whenever a stamp file is rewritten: for a FITS/MEDS file its head (the primary header,
the ``object_data`` header and the start of the table) and its tail; for a Zarr store
its metadata files plus the total size and newest modification time of every file in
it. Reading stays O(1) per file (O(files) for a store), so the driver can fingerprint
every input of a survey when it plans.
"""

from __future__ import annotations

import hashlib
import os
from datetime import UTC, datetime

#: bytes hashed at the start of a file: FITS headers and the head of object_data live
#: there, so a rewritten MEDS file (new seed, new sizes) changes them
HEAD_BYTES = 1 << 16
#: bytes hashed at the end of a file (the last pixels written)
TAIL_BYTES = 1 << 16
#: Zarr metadata file names (v2 and v3) whose contents are hashed
_ZARR_META = (".zarray", ".zattrs", ".zgroup", ".zmetadata", "zarr.json")


def fingerprint(path: str | os.PathLike) -> dict:
    """Fingerprint of one input file or Zarr store.

    Parameters
    ----------
    path : str or os.PathLike
        A file or a directory (Zarr store).

    Returns
    -------
    dict
        ``{"size": bytes, "mtime_ns": int, "hash": hex str}``; equal dicts mean the
        input is (to the precision of the checks) the one fingerprinted before.
    """
    path = os.fspath(path)
    h = hashlib.blake2b(digest_size=16)
    if os.path.isdir(path):
        size, mtime = 0, 0
        for root, dirs, files in os.walk(path):
            dirs.sort()
            for name in sorted(files):
                full = os.path.join(root, name)
                st = os.stat(full)
                size += st.st_size
                mtime = max(mtime, st.st_mtime_ns)
                if name in _ZARR_META:
                    h.update(os.path.relpath(full, path).encode())
                    with open(full, "rb") as fh:
                        h.update(fh.read())
        return {"size": size, "mtime_ns": mtime, "hash": h.hexdigest()}
    st = os.stat(path)
    with open(path, "rb") as fh:
        h.update(fh.read(HEAD_BYTES))
        if st.st_size > HEAD_BYTES:
            fh.seek(max(HEAD_BYTES, st.st_size - TAIL_BYTES))
            h.update(fh.read(TAIL_BYTES))
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "hash": h.hexdigest()}


def token(fp: dict) -> str:
    """The fingerprint as one short string (stored in every catalog part)."""
    return f"{fp['size']}-{fp['mtime_ns']}-{fp['hash']}"


def describe_change(old: dict, new: dict) -> str:
    """What differs between two fingerprints, in words (``"size 10 -> 12 bytes, ..."``).

    Fingerprints that carry a ``description`` (a source described by its parameters, such
    as a streamed simulation) are compared by its entries (``"seed 1 -> 2"``).
    """
    old_d, new_d = old.get("description"), new.get("description")
    if isinstance(old_d, dict) and isinstance(new_d, dict):
        keys = sorted(k for k in old_d.keys() | new_d.keys() if old_d.get(k) != new_d.get(k))
        if keys:
            return ", ".join(f"{k} {old_d.get(k)!r} -> {new_d.get(k)!r}" for k in keys)
    changes = []
    if old.get("size") != new.get("size"):
        changes.append(f"size {old.get('size')} -> {new.get('size')} bytes")
    if old.get("mtime_ns") != new.get("mtime_ns"):
        changes.append(f"modified {_when(old.get('mtime_ns'))} -> {_when(new.get('mtime_ns'))}")
    if old.get("hash") != new.get("hash"):
        changes.append("content differs")
    return ", ".join(changes) or "unchanged"


def _when(mtime_ns) -> str:
    if mtime_ns is None:
        return "unknown"
    return datetime.fromtimestamp(mtime_ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f UTC")
