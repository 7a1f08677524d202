"""Assertions for mcalflow's data containers that name what differs.

Plain functions that raise ``AssertionError`` (through :mod:`numpy.testing`), usable from
pytest or any other runner:

- :func:`assert_sums_equal`: two :class:`~mcalflow.stats.ShearSums` with the same
  variables, coordinates and attributes and equal values (NaN equal to NaN), as runs
  that differ only in batching, workers or resumption must give;
- :func:`assert_sums_allclose`: the same up to rounding (sums added in another order);
- :func:`assert_tables_equal`: catalog tables bit for bit (NaN equal to NaN of the same
  bits, ``-0.0`` not equal to ``0.0``), column by column, optionally on some rows;
- :func:`assert_batches_equal`: two :class:`~mcalflow.stamps.StampBatch`, field by field,
  dtypes included.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from mcalflow.stamps import StampBatch
from mcalflow.stats.sums import ShearSums

#: variables of a ShearSums that count objects: equal whatever the order of the sums
_COUNTS = ("nobj",)


def _assert_same_layout(a: ShearSums, b: ShearSums) -> None:
    """Same variables (in order), dimensions, coordinates and attributes."""
    da, db = a.dataset, b.dataset
    assert list(da.data_vars) == list(db.data_vars), (list(da.data_vars), list(db.data_vars))
    assert dict(da.sizes) == dict(db.sizes), (dict(da.sizes), dict(db.sizes))
    for name in da.coords:
        assert name in db.coords, f"coordinate {name!r} missing from the second sums"
        np.testing.assert_array_equal(da[name].values, db[name].values,
                                      err_msg=f"coordinate {name}")
    assert set(da.coords) == set(db.coords), (sorted(da.coords), sorted(db.coords))
    assert da.attrs == db.attrs, (da.attrs, db.attrs)


def assert_sums_equal(a: ShearSums, b: ShearSums) -> None:
    """Two ShearSums are equal: layout, attributes and every value (NaN equals NaN).

    Parameters
    ----------
    a, b : ShearSums

    Raises
    ------
    AssertionError
        Naming the first variable, coordinate or attribute that differs.
    """
    _assert_same_layout(a, b)
    for name, var in a.dataset.data_vars.items():
        other = b.dataset[name]
        assert var.dims == other.dims, (name, var.dims, other.dims)
        np.testing.assert_array_equal(var.values, other.values, err_msg=name, strict=True)


def assert_sums_allclose(a: ShearSums, b: ShearSums, rtol: float = 1e-12) -> None:
    """Two ShearSums agree to ``rtol``: same layout, equal counts, sums close.

    A sum may be zero where its neighbours are not, so each variable is compared with
    an absolute tolerance of ``rtol`` times its largest magnitude in ``b``.

    Parameters
    ----------
    a, b : ShearSums
    rtol : float
        Relative tolerance (1e-12: sums of the same terms added in another order).

    Raises
    ------
    AssertionError
    """
    _assert_same_layout(a, b)
    for name, var in a.dataset.data_vars.items():
        x, y = var.values, b.dataset[name].values
        if name in _COUNTS:
            np.testing.assert_array_equal(x, y, err_msg=name)
            continue
        scale = np.abs(y).max() if y.size else 0.0
        np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * scale, err_msg=name)


def _column(table: pa.Table, name: str) -> np.ndarray:
    values = table.column(name).to_numpy(zero_copy_only=False)
    if values.dtype.kind in "fc":  # compare the bits: NaN == NaN, -0.0 != 0.0
        values = values.view(f"u{values.dtype.itemsize}")
    return values


def assert_tables_equal(
    got: pa.Table,
    want: pa.Table,
    columns: Sequence[str] | None = None,
    rows: np.ndarray | Sequence[int] | None = None,
) -> None:
    """Two tables (e.g. catalogs sorted by id) hold the same bits, column by column.

    Parameters
    ----------
    got, want : pyarrow.Table
    columns : sequence of str, optional
        The columns to compare; default all, and the column names must then be equal.
    rows : array of int or bool, optional
        The rows to compare (e.g. the unflagged ones); default all, and the numbers of
        rows must then be equal.

    Raises
    ------
    AssertionError
        Naming the first column that differs.
    """
    if columns is None:
        assert got.column_names == want.column_names, (got.column_names, want.column_names)
        columns = got.column_names
    if rows is None:
        assert got.num_rows == want.num_rows, (got.num_rows, want.num_rows)
    for name in columns:
        x, y = _column(got, name), _column(want, name)
        if rows is not None:
            x, y = x[rows], y[rows]
        np.testing.assert_array_equal(x, y, err_msg=name, strict=True)


def assert_batches_equal(got: StampBatch, want: StampBatch) -> None:
    """Two StampBatches have the same fields: None where ``want`` has None, else the
    same dtype, shape and values.

    Parameters
    ----------
    got, want : StampBatch

    Raises
    ------
    AssertionError
        Naming the first field that differs.
    """
    for name in StampBatch.__dataclass_fields__:
        a, b = getattr(got, name), getattr(want, name)
        if b is None:
            assert a is None, name
        else:
            assert a is not None, name
            assert a.dtype == b.dtype, name
            np.testing.assert_array_equal(a, b, err_msg=name, strict=True)
