"""KITTI velodyne scans: ``.bin`` files of ``(N,4) float32`` rows ``x, y, z, reflectance``.

The points are in the velodyne (lidar) frame, z up; reflectance is in 0-1. KITTI odometry and
KITTI raw use the same layout. Timestamps live in a separate ``times.txt``, so none is set here.
"""

from __future__ import annotations

import os


from ..types import Scan
from .scan import read_float32_records, scan_from_arrays

KITTI_COLUMNS = 4


def read_kitti_bin(path: str | os.PathLike) -> Scan:
    """Read a KITTI velodyne ``.bin`` into a Scan (points (N,3) float32, intensity (N,) float32 0-1).

    Raises ``FileNotFoundError`` when missing and :class:`ScanFormatError` when the size is not a
    multiple of 16 bytes (4 float32 per point) or the file is empty.
    """
    p, rows = read_float32_records(path, KITTI_COLUMNS, "a KITTI velodyne .bin")
    return scan_from_arrays(p, rows[:, :3], intensity=rows[:, 3])
