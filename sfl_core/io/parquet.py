"""Parquet point clouds: one scan per ``.parquet`` file, one row per point.

The layout written by pointcloudset (``part.<k>.parquet``, one frame per part, with a dask
``_metadata`` sidecar and a ``meta.json`` holding the frame timestamps) and by pandas / pyarrow
``to_parquet`` of a point table. Columns: ``x, y, z`` (any real dtype, metres, sensor frame, z up)
are required; the intensity is read from the first of ``intensity``, ``i``, ``reflectance`` or
``reflectivity`` present; ``ring`` / ``laser_number`` when present. pyarrow reads the file; pandas
is not needed.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import ScanFormatError
from ..types import Scan
from .arrow import XYZ_COLUMNS as PARQUET_XYZ_COLUMNS
from .arrow import check_xyz_columns, is_numeric
from .scan import check_scan_file, scan_from_arrays
_INTENSITY_COLUMNS = ("intensity", "i", "reflectance", "reflectivity")
_RING_COLUMNS = ("ring", "laser_number")


def read_parquet_scan(path: str | os.PathLike) -> Scan:
    """Read a ``.parquet`` point table into a Scan (points (N,3) float32, sensor frame, z up).

    Raises ``FileNotFoundError`` when missing and :class:`ScanFormatError` naming the file when it
    is not a Parquet file, lacks any of x, y, z, has non-numeric coordinates or has no rows.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = check_scan_file(path)
    try:
        schema = pq.read_schema(p)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise ScanFormatError(p, f"could not be read as a Parquet file: {e}") from None
    check_xyz_columns(p, schema)
    names = schema.names
    intensity_col = next((c for c in _INTENSITY_COLUMNS if c in names and is_numeric(schema, c)), None)
    ring_col = next((c for c in _RING_COLUMNS if c in names and is_numeric(schema, c)), None)
    wanted = [*PARQUET_XYZ_COLUMNS, *(c for c in (intensity_col, ring_col) if c)]
    try:
        table = pq.read_table(p, columns=wanted)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise ScanFormatError(p, f"could not be read as a Parquet file: {e}") from None
    if table.num_rows == 0:
        raise ScanFormatError(p, "contains no points")

    def column_f32(name: str) -> np.ndarray:
        return table.column(name).cast(pa.float32()).to_numpy()

    xyz = np.stack([column_f32(c) for c in PARQUET_XYZ_COLUMNS], axis=1)
    notes: list[str] = []
    intensity = column_f32(intensity_col) if intensity_col else None
    if intensity_col and intensity_col != "intensity":
        notes.append(f"intensity read from column {intensity_col!r}")
    ring = None
    if ring_col:
        if table.column(ring_col).null_count:
            notes.append(f"{ring_col} has missing values, so no ring index was read")
        else:
            ring = table.column(ring_col).to_numpy()
    return scan_from_arrays(p, xyz, intensity=intensity, ring=ring, notes=notes)
