"""Uniform, lazy column access to pyarrow Tables/RecordBatches, DataFrames and dicts."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pyarrow.compute as pc


class Columns:
    """Read-only view of a table as named 1-D numpy arrays, converted on first use.

    Parameters
    ----------
    table : pyarrow.Table, pyarrow.RecordBatch, pandas.DataFrame or mapping of arrays
    """

    def __init__(self, table):
        self._cache: dict[str, np.ndarray] = {}
        if hasattr(table, "column_names") and hasattr(table, "num_rows"):  # pyarrow
            self.names = list(table.column_names)
            self.nrows = int(table.num_rows)
            self._get = lambda name: _arrow_to_numpy(table.column(name))
        elif hasattr(table, "columns") and hasattr(table, "iloc"):  # pandas
            self.names = [str(c) for c in table.columns]
            self.nrows = len(table)
            self._get = lambda name: table[name].to_numpy()
        elif isinstance(table, Mapping):
            self.names = list(table)
            lengths = {len(np.asarray(v)) for v in table.values()}
            if len(lengths) > 1:
                raise ValueError(f"columns of unequal lengths {sorted(lengths)}")
            self.nrows = lengths.pop() if lengths else 0
            self._get = lambda name: np.asarray(table[name])
        else:
            raise TypeError(
                f"expected a pyarrow Table, pandas DataFrame or dict of arrays, "
                f"got {type(table).__name__}"
            )

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            if name not in self.names:
                raise KeyError(f"column {name!r} not in table (have {self.names})")
            self._cache[name] = self._get(name)
        return self._cache[name]


def as_columns(table) -> Columns:
    """Wrap ``table`` as :class:`Columns` (a no-op for a Columns)."""
    return table if isinstance(table, Columns) else Columns(table)


def _arrow_to_numpy(col) -> np.ndarray:
    """Arrow (Chunked)Array to numpy; nulls become NaN so they fail every comparison."""
    if col.null_count:
        col = pc.cast(col, "float64").fill_null(np.nan)
    return np.asarray(
        col.to_numpy(zero_copy_only=False) if hasattr(col, "buffers") else col.to_numpy()
    )
