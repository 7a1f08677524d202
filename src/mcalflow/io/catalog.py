"""Parquet catalog parts: schema-enforced, atomic writes and deterministic reads."""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Callable, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from mcalflow.errors import InputNotFoundError, McalflowValueError
from mcalflow.io.protocol import input_stem
from mcalflow.schema import catalog_schema

PART_SUFFIX = ".parquet"
#: key of the part's provenance (input fingerprint, object range) in the Parquet footer
PART_META_KEY = b"mcalflow.part"


def part_name(input_name: str, start: int) -> str:
    """File name of the catalog part for objects from ``start`` of input ``input_name``.

    Parameters
    ----------
    input_name : str
        Input name or path (directory and ``.fits``/``.zarr`` suffixes are dropped).
    start : int
        Index of the partition's first object.

    Returns
    -------
    str
        ``"{stem}-{start:010d}.parquet"`` with characters outside ``[A-Za-z0-9._-]``
        replaced by ``_``, so names sort in object order.
    """
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", input_stem(input_name)) or "input"
    if int(start) < 0:
        raise ValueError(f"start must be >= 0, got {start}")
    return f"{stem}-{int(start):010d}{PART_SUFFIX}"


def conform(table: pa.Table) -> pa.Table:
    """Cast ``table`` to the catalog schema (column order, types, descriptions).

    Raises
    ------
    ValueError
        Naming missing or unexpected columns, or columns that cannot be cast.
    """
    schema = catalog_schema()
    # sets: both name lists are built afresh at each access (1.4 ms a part as lists)
    have, want = set(table.column_names), set(schema.names)
    missing = [n for n in schema.names if n not in have]
    extra = [n for n in table.column_names if n not in want]
    if missing or extra:
        raise ValueError(
            f"table does not match the catalog schema: missing {missing}, unexpected {extra}"
        )
    try:
        return table.select(schema.names).cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
        raise ValueError(f"table cannot be cast to the catalog schema: {err}") from err


def write_part(table: pa.Table, path: str | os.PathLike, provenance: dict | None = None) -> str:
    """Write one catalog part atomically.

    The table is written to a temporary file in the destination directory, fsynced and
    renamed over ``path``, so readers (and resumed runs) see either the whole part or
    none of it.

    Parameters
    ----------
    table : pyarrow.Table
        Measurement table; cast to :func:`mcalflow.schema.catalog_schema`.
    path : str or os.PathLike
        Destination ``.parquet`` file; its directory is created if needed.
    provenance : dict, optional
        JSON-able record of what the part was measured from (input, range, input
        fingerprint), stored in the footer under :data:`PART_META_KEY` and read back by
        :func:`part_info`.

    Returns
    -------
    str
        ``path``.
    """
    table = conform(table)
    if provenance is not None:
        meta = dict(table.schema.metadata or {})
        meta[PART_META_KEY] = json.dumps(provenance, sort_keys=True).encode()
        table = table.replace_schema_metadata(meta)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            # no dictionary pages: the columns are measured floats, nearly all distinct;
            # building dictionaries only to drop them took 2/3 of the write (3.3 -> 1.2
            # ms per 500-row part), and the file is 10% smaller without them
            pq.write_table(table, fh, use_dictionary=False)
            fh.flush()
            os.fsync(fh.fileno())

    return write_atomic(path, write)


def write_atomic(path: str | os.PathLike, write: Callable[[str], None]) -> str:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place.

    Readers see the whole file or none of it; the temporary file is removed on failure.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".",
                               suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        # mkstemp makes the file 0600; outputs get the mode any new file would get
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    _fsync_dir(directory)
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> str:
    """Write ``data`` to ``path`` atomically (fsynced; whole or absent)."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())

    return write_atomic(path, write)


def part_info(path: str | os.PathLike) -> tuple[int, dict | None] | None:
    """Row count and provenance of a part, or None when it does not read back.

    Only the footer is read: a missing, empty, truncated or otherwise corrupt file gives
    None, a part written without provenance gives ``(rows, None)``.
    """
    try:
        meta = pq.read_metadata(os.fspath(path))
    except (OSError, pa.ArrowException):
        return None
    kv = meta.metadata or {}
    raw = kv.get(PART_META_KEY)
    try:
        provenance = None if raw is None else json.loads(raw)
    except ValueError:
        provenance = None
    return meta.num_rows, provenance


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: the process umask, read once at import (reading it means setting it, which is not
#: safe to do while other threads create files)
_UMASK = _read_umask()


def _fsync_dir(directory: str) -> None:
    """Persist the rename itself (best effort: not every platform allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def list_parts(directory: str | os.PathLike) -> list[str]:
    """Catalog parts in ``directory``, sorted by name (hidden temp files excluded)."""
    directory = os.fspath(directory)
    if not os.path.isdir(directory):
        raise InputNotFoundError(f"catalog directory not found: {directory}")
    names = sorted(
        n for n in os.listdir(directory) if n.endswith(PART_SUFFIX) and not n.startswith(".")
    )
    return [os.path.join(directory, n) for n in names]


def read_catalog(
    dir_or_paths: str | os.PathLike | Iterable[str | os.PathLike],
    columns: list[str] | None = None,
) -> pa.Table:
    """Read catalog parts into one table, ordered by part name.

    Parameters
    ----------
    dir_or_paths : str, os.PathLike or iterable
        A directory of parts or explicit part files.
    columns : list of str, optional
        Columns to read (default all).

    Returns
    -------
    pyarrow.Table
        With the catalog schema (restricted to ``columns``); empty if there are no parts.
    """
    if isinstance(dir_or_paths, str | os.PathLike) and os.path.isdir(dir_or_paths):
        paths = list_parts(dir_or_paths)
    else:
        if isinstance(dir_or_paths, str | os.PathLike):
            dir_or_paths = [dir_or_paths]
        paths = sorted((os.fspath(p) for p in dir_or_paths), key=lambda p: (os.path.basename(p), p))
        for p in paths:
            if not os.path.exists(p):
                raise InputNotFoundError(f"catalog part not found: {p}")
    schema = catalog_schema()
    if columns is not None:
        unknown = [c for c in columns if c not in schema.names]
        if unknown:
            raise McalflowValueError("unknown catalog column(s)", unknown)
        schema = pa.schema([schema.field(c) for c in columns])
    tables = [pq.read_table(p, columns=schema.names).cast(schema) for p in paths]
    if not tables:
        return schema.empty_table()
    return pa.concat_tables(tables)
