"""Argoverse 2 LiDAR sweeps: ``sensors/lidar/<timestamp_ns>.feather`` Arrow tables.

Columns in the released files: ``x, y, z`` (float16, metres, ego-vehicle frame, z up),
``intensity`` (uint8, 0-255), ``laser_number`` (uint8, the beam of either VLP-32C),
``offset_ns`` (int32, time of the point after the sweep timestamp). Only x, y, z are required.
The sweep time is the file stem in nanoseconds. pyarrow reads the table; pandas is not needed.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import ScanFormatError
from ..types import Scan
from .arrow import XYZ_COLUMNS as AV2_XYZ_COLUMNS
from .arrow import check_xyz_columns, is_numeric
from .scan import check_scan_file, scan_from_arrays


def av2_timestamp(stem: str) -> float | None:
    """Seconds from an Argoverse 2 sweep stem such as ``"315966265259836000"`` (nanoseconds), else None."""
    return int(stem) / 1e9 if stem.isdigit() else None


def read_av2_feather(path: str | os.PathLike) -> Scan:
    """Read an Argoverse 2 sweep ``.feather`` into a Scan.

    Returns points (N,3) float32 (ego frame, z up), intensity (N,) float32 0-255 when the column
    exists, ring (N,) int32 from ``laser_number`` when it exists, and the timestamp in seconds from
    the file stem, and each row's capture time ``time`` (N,) float32 in seconds after it from
``offset_ns`` when that column exists (the labeller uses it to undo the smear of fast objects
across the two lidars' spins; see :mod:`sfl_core.labeller.capture`). Raises
    ``FileNotFoundError`` when missing and :class:`ScanFormatError` when the file is not an Arrow
    table, lacks any of x, y, z, has non-numeric coordinate columns or has no rows.
    """
    import pyarrow as pa
    import pyarrow.feather as feather

    p = check_scan_file(path)
    try:
        table = feather.read_table(p, memory_map=True)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise ScanFormatError(p, f"could not be read as a Feather (Arrow IPC) table: {e}") from None

    names = table.column_names
    check_xyz_columns(p, table.schema)

    def numeric(name: str) -> bool:
        return is_numeric(table.schema, name)

    if table.num_rows == 0:
        raise ScanFormatError(p, "contains no points")

    def column_f32(name: str) -> np.ndarray:
        # Casting in Arrow turns nulls into NaN and float16 into float32 without a float64 detour.
        return table.column(name).cast(pa.float32()).to_numpy()

    xyz = np.stack([column_f32(c) for c in AV2_XYZ_COLUMNS], axis=1)
    notes: list[str] = []
    intensity = None
    if "intensity" in names and numeric("intensity"):
        intensity = column_f32("intensity")
    ring = None
    if "laser_number" in names and numeric("laser_number"):
        if table.column("laser_number").null_count:
            notes.append("laser_number has missing values, so no ring index was read")
        else:
            ring = table.column("laser_number").to_numpy()
    time = None
    if "offset_ns" in names and numeric("offset_ns"):
        if table.column("offset_ns").null_count:
            notes.append("offset_ns has missing values, so no per-point time was read")
        else:
            time = table.column("offset_ns").cast(pa.float64()).to_numpy() * 1e-9
    return scan_from_arrays(
        p, xyz, intensity=intensity, ring=ring, timestamp=av2_timestamp(p.stem), time=time, notes=notes
    )
