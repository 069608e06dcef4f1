"""nuScenes LIDAR_TOP sweeps: ``.pcd.bin`` files of ``(N,5) float32`` rows.

Columns are ``x, y, z, intensity, ring index``; points are in the sensor frame (z up), intensity is
0-255 and the ring index (0-31 on the HDL-32E) is stored as a float. Sample file names end in
``__<microseconds>.pcd.bin``; that time is used as the scan timestamp when present.
"""

from __future__ import annotations

import os
import re


from ..types import Scan
from .scan import read_float32_records, scan_from_arrays

NUSCENES_COLUMNS = 5
_TIME_IN_NAME = re.compile(r"__(\d{16})\.pcd\.bin$", re.IGNORECASE)


def nuscenes_timestamp(name: str) -> float | None:
    """Seconds from a nuScenes file name ``..._LIDAR_TOP__1535657659698499.pcd.bin`` (microseconds), else None."""
    m = _TIME_IN_NAME.search(name)
    return int(m.group(1)) / 1e6 if m else None


def read_nuscenes_bin(path: str | os.PathLike) -> Scan:
    """Read a nuScenes ``.pcd.bin`` into a Scan.

    Returns points (N,3) float32 (sensor frame, z up), intensity (N,) float32 0-255, ring (N,) int32
    and the timestamp encoded in the file name, if any. Raises ``FileNotFoundError`` when missing
    and :class:`ScanFormatError` when the size is not a multiple of 20 bytes, the file is empty or
    the ring column holds non-integers (a sign the file is not nuScenes).
    """
    p, rows = read_float32_records(path, NUSCENES_COLUMNS, "a nuScenes .pcd.bin")
    return scan_from_arrays(
        p, rows[:, :3], intensity=rows[:, 3], ring=rows[:, 4], timestamp=nuscenes_timestamp(p.name)
    )
