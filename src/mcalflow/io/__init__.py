"""Input and output: MEDS files (fitsio), Zarr stamp stores (xarray), Parquet catalogs.

Every stamp reader follows :class:`StampSource` (``name``, ``len``,
``read_batch(start, stop) -> StampBatch``), holds only a path and is picklable, so
Dask tasks each open and read their own slice.
"""

from mcalflow.errors import InputError, MEDSError, ZarrStoreError
from mcalflow.io.catalog import list_parts, part_name, read_catalog, write_part
from mcalflow.io.inputs import InMemoryStamps, expand_inputs, open_input
from mcalflow.io.meds import MEDSFile
from mcalflow.io.meds_write import MEDSWriter, write_meds
from mcalflow.io.protocol import StampSource
from mcalflow.io.zarr_store import ZarrStamps, write_zarr

__all__ = [
    "InMemoryStamps", "InputError", "MEDSError", "MEDSFile", "MEDSWriter", "StampSource",
    "ZarrStamps", "ZarrStoreError", "expand_inputs", "list_parts", "open_input", "part_name",
    "read_catalog", "write_meds", "write_part", "write_zarr",
]
