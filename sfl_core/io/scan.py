"""Read one LiDAR scan from any supported file into a :class:`~sfl_core.types.Scan`.

``load_scan(path)`` picks a reader by extension (or by ``format=``), and always returns points in
the canonical ``"lidar"`` frame (x forward, y left, z up). Every reader follows the same row policy
(see :mod:`sfl_core.types`): all rows of the file are kept in file order, rows with a non-finite
coordinate are masked in ``Scan.valid`` rather than dropped, and points are ``(N,3) float32``.

=============  ==================  =================================================
format         extensions          layout
=============  ==================  =================================================
``kitti``      ``.bin``            (N,4) float32 x, y, z, reflectance
``nuscenes``   ``.pcd.bin``        (N,5) float32 x, y, z, intensity, ring index
``argoverse2`` ``.feather``        Arrow table with columns x, y, z, intensity, ...
``npy``        ``.npy``            (N,>=3) numbers, or a structured array with x, y, z
``npz``        ``.npz``            one named (N,>=3) array, optional ``intensity``
``pcd``        ``.pcd``            PCL point cloud (read with open3d)
``ply``        ``.ply``            PLY vertices (read with open3d)
``xyz``        ``.xyz``, ``.txt``  text, >=3 whitespace- or comma-separated columns
``parquet``    ``.parquet``        Parquet table with columns x, y, z [, intensity / i]
=============  ==================  =================================================

The readers live in :mod:`.kitti`, :mod:`.nuscenes`, :mod:`.argoverse2`, :mod:`.parquet` and :mod:`.generic`; they
are imported only when a file of their kind is read, so importing this module stays cheap.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from ..errors import ScanFormatError
from ..frames import Frame, camera_to_lidar, check_frame
from ..types import Scan

ScanFormat = Literal["kitti", "nuscenes", "argoverse2", "npy", "npz", "pcd", "ply", "xyz", "parquet"]
SCAN_FORMATS: tuple[str, ...] = ("kitti", "nuscenes", "argoverse2", "npy", "npz", "pcd", "ply", "xyz", "parquet")

# Longer suffixes come first so that ".pcd.bin" wins over ".bin".
_FORMAT_BY_EXTENSION: dict[str, ScanFormat] = {
    ".pcd.bin": "nuscenes",
    ".bin": "kitti",
    ".feather": "argoverse2",
    ".npy": "npy",
    ".npz": "npz",
    ".pcd": "pcd",
    ".ply": "ply",
    ".xyz": "xyz",
    ".txt": "xyz",
    ".parquet": "parquet",
}
SCAN_EXTENSIONS: tuple[str, ...] = tuple(_FORMAT_BY_EXTENSION)

CAMERA_NOTE = "converted from camera frame (x right, y down, z forward) to lidar frame"

# Above this magnitude (metres) float32 spacing exceeds 1 cm, so coordinates lose real precision.
_FLOAT32_SAFE_RANGE = 1.0e5


def detect_scan_format(path: str | os.PathLike) -> ScanFormat:
    """Return the scan format implied by the extension of ``path`` (case-insensitive; no file access).

    ``.pcd.bin`` is nuScenes, any other ``.bin`` is KITTI. Raises :class:`ScanFormatError` naming the
    file and the supported extensions when the extension is unknown.
    """
    name = Path(path).name.lower()
    for ext, fmt in _FORMAT_BY_EXTENSION.items():
        if name.endswith(ext) and len(name) > len(ext):
            return fmt
    suffix = Path(name).suffix or "(none)"
    raise ScanFormatError(
        path,
        f"unknown scan file type {suffix!r}; supported extensions are {', '.join(SCAN_EXTENSIONS)}",
    )


def is_scan_file(path: str | os.PathLike) -> bool:
    """True when the extension of ``path`` is one :func:`load_scan` can read (no file access)."""
    try:
        detect_scan_format(path)
    except ScanFormatError:
        return False
    return True


def read_float32_records(path: str | os.PathLike, columns: int, what: str) -> tuple[Path, np.ndarray]:
    """Read a headerless little-endian float32 record file into ``(path, rows (N, columns))``.

    The layout of KITTI ``.bin`` (4 columns) and nuScenes ``.pcd.bin`` (5 columns) files. Raises
    ``FileNotFoundError`` when missing and :class:`ScanFormatError` when the size is not a
    multiple of the record size (naming ``what`` the file then is not) or the file is empty.
    """
    p = check_scan_file(path)
    size = p.stat().st_size
    row_bytes = columns * 4
    if size % row_bytes:
        raise ScanFormatError(
            p, f"size {size} bytes is not a multiple of {row_bytes} ({columns} float32 per point), so it is not {what}"
        )
    if size == 0:
        raise ScanFormatError(p, "contains no points")
    return p, np.fromfile(p, dtype="<f4").reshape(-1, columns)


def check_scan_file(path: str | os.PathLike) -> Path:
    """Return ``path`` as a :class:`Path` after checking it is an existing regular file.

    Raises ``FileNotFoundError`` (missing) or :class:`ScanFormatError` (a directory), naming it.
    """
    p = Path(path)
    if not p.exists():
        # One argument only: an OSError given a filename but no errno prints "[Errno None] None: ...".
        raise FileNotFoundError(f"{p}: scan file does not exist")
    if p.is_dir():
        raise ScanFormatError(p, "is a directory, not a scan file")
    return p


def scan_from_arrays(
    path: str | os.PathLike,
    xyz: np.ndarray,
    *,
    intensity: np.ndarray | None = None,
    ring: np.ndarray | None = None,
    timestamp: float | None = None,
    time: np.ndarray | None = None,
    notes: Sequence[str] = (),
) -> Scan:
    """Build a lidar-frame :class:`Scan` from decoded columns, applying the shared row policy.

    path: the file the columns came from (used in messages and ``Scan.path``).
    xyz: (N,3) real numbers, any float or integer dtype; cast to C-contiguous float32.
    intensity: (N,) real numbers or None; cast to float32.
    ring: (N,) integer-valued numbers or None; cast to int32.
    timestamp: seconds or None.
    time: (N,) real numbers or None, each row's capture time (s after ``timestamp``); cast to float32.
    notes: remarks from the reader; a note on masked non-finite rows is appended here.

    Raises :class:`ScanFormatError` when there are no rows, when every row is non-finite, when a
    column's length differs from ``N``, when ``ring`` holds non-integer values, or when ``time``
    is not finite on a finite row.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ScanFormatError(path, f"decoded coordinates have shape {xyz.shape}, expected (N, 3)")
    n = xyz.shape[0]
    if n == 0:
        raise ScanFormatError(path, "contains no points")
    notes = list(notes)
    with np.errstate(over="ignore", invalid="ignore"):
        points = np.ascontiguousarray(xyz, dtype=np.float32)
    valid = np.isfinite(points).all(axis=1)
    n_bad = n - int(np.count_nonzero(valid))
    if n_bad == n:
        raise ScanFormatError(path, f"all {n} rows have non-finite coordinates (NaN or inf)")
    if n_bad:
        notes.append(f"{n_bad} of {n} rows have non-finite coordinates and are masked")
    largest = float(np.abs(points[valid]).max())
    if largest > _FLOAT32_SAFE_RANGE:
        step = float(np.spacing(np.float32(largest)))
        notes.append(
            f"coordinates reach {largest:.3g} m, where float32 resolves only {step:.2g} m; "
            "subtract a local origin before saving to keep precision"
        )

    if intensity is not None:
        intensity = np.asarray(intensity)
        if intensity.shape != (n,):
            raise ScanFormatError(path, f"intensity has shape {intensity.shape}, expected ({n},)")
        intensity = np.ascontiguousarray(intensity, dtype=np.float32)
    if ring is not None:
        ring = _ring_to_int(path, np.asarray(ring), n)
    if time is not None:
        time = np.asarray(time)
        if time.shape != (n,):
            raise ScanFormatError(path, f"the per-point time has shape {time.shape}, expected ({n},)")
        time = np.ascontiguousarray(time, dtype=np.float32)
        bad = int(np.count_nonzero(valid & ~np.isfinite(time)))
        if bad:
            raise ScanFormatError(path, f"the per-point time is missing or not finite on {bad} rows")
    return Scan(
        points=points, valid=valid, intensity=intensity, path=str(path), frame="lidar",
        timestamp=timestamp, ring=ring, notes=tuple(notes), time=time,
    )


def _ring_to_int(path: str | os.PathLike, ring: np.ndarray, n: int) -> np.ndarray:
    if ring.shape != (n,):
        raise ScanFormatError(path, f"ring index has shape {ring.shape}, expected ({n},)")
    if ring.dtype.kind in "iu":
        return ring.astype(np.int32)
    if ring.dtype.kind != "f":
        raise ScanFormatError(path, f"ring index has dtype {ring.dtype}, expected integers")
    ok = np.isfinite(ring) & (ring == np.round(ring)) & (ring >= 0) & (ring < 2**15)
    if not ok.all():
        bad = int(np.flatnonzero(~ok)[0])
        raise ScanFormatError(
            path, f"ring index of row {bad} is {ring[bad]!r}, not a small non-negative integer"
        )
    return ring.astype(np.int32)


def load_scan(
    path: str | os.PathLike,
    *,
    format: ScanFormat | None = None,
    frame: Frame = "lidar",
    key: str | None = None,
) -> Scan:
    """Read one scan file into a :class:`Scan` in the canonical lidar frame.

    path: the scan file.
    format: one of :data:`SCAN_FORMATS`; by default taken from the extension (:func:`detect_scan_format`).
    frame: the convention the FILE is in. ``"camera"`` (x right, y down, z forward) is converted to
        ``"lidar"`` with :func:`sfl_core.frames.camera_to_lidar` and a note says so.
    key: for ``.npz`` files, the name of the array holding the points.

    Returns a Scan with ``points (N,3) float32`` (all rows, in file order), ``valid (N,) bool``,
    and ``intensity`` / ``ring`` / ``timestamp`` when the file has them.

    Raises ``FileNotFoundError`` for a missing file, :class:`ScanFormatError` (a ``ValueError``)
    for an unreadable, empty or malformed one, and ``ValueError`` for bad arguments.
    """
    frame = check_frame(frame)
    if format is not None and format not in SCAN_FORMATS:
        raise ValueError(f"unknown scan format {format!r}; expected one of {', '.join(SCAN_FORMATS)}")
    p = check_scan_file(path)
    fmt: ScanFormat = format if format is not None else detect_scan_format(p)
    if key is not None and fmt != "npz":
        raise ValueError(f"key={key!r} applies only to .npz files, but {p} is read as {fmt}")

    if fmt == "kitti":
        from .kitti import read_kitti_bin
        scan = read_kitti_bin(p)
    elif fmt == "nuscenes":
        from .nuscenes import read_nuscenes_bin
        scan = read_nuscenes_bin(p)
    elif fmt == "argoverse2":
        from .argoverse2 import read_av2_feather
        scan = read_av2_feather(p)
    elif fmt == "parquet":
        from .parquet import read_parquet_scan
        scan = read_parquet_scan(p)
    else:
        from . import generic
        if fmt == "npz":
            scan = generic.read_npz(p, key=key)
        else:
            reader = {"npy": generic.read_npy, "pcd": generic.read_pcd,
                      "ply": generic.read_ply, "xyz": generic.read_xyz}[fmt]
            scan = reader(p)

    if frame == "camera":
        with np.errstate(invalid="ignore"):
            points = camera_to_lidar(scan.points)
        scan = dataclasses.replace(scan, points=points, notes=scan.notes + (CAMERA_NOTE,))
    return scan
