"""Range crop of a scan: which rows lie inside the working volume.

All points are in the canonical lidar frame (x forward, y left, z up, sensor at the origin).

Two shapes of volume::

    mode="box"     max(|x|, |y|) < limit               (bird's-eye square, 2*limit wide)
    mode="radius"  sqrt(x^2 + y^2) < limit              (bird's-eye disc)

Either can add a height bound ``|z| < z_limit``. RSF's crop is the cube max(|x|,|y|,|z|) < 35, which is
``mode="box", limit=35, z_limit=35``; the scoring protocol of :mod:`sfl_core.metrics` is the square
without a height bound. ``front_only`` further keeps the forward wedge ``x > 0`` and
``|atan2(y, x)| < front_fov_deg / 2`` (the camera-view crop of the stereo KITTI benchmarks).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

CropMode = Literal["box", "radius"]
CROP_MODES: tuple[str, ...] = ("box", "radius")


def _check_points(name: str, points: object) -> np.ndarray:
    """Return ``points`` if it is an ``(N,3)`` float array, else raise ``ValueError`` naming ``name``."""
    if not isinstance(points, np.ndarray):
        raise ValueError(f"{name} must be a numpy array of shape (N, 3), got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise ValueError(f"{name} must hold floats, got dtype {points.dtype}")
    return points


def crop_mask(
    points: np.ndarray,
    *,
    mode: CropMode = "box",
    limit: float = 35.0,
    z_limit: float | None = None,
    front_only: bool = False,
    front_fov_deg: float = 90.0,
) -> np.ndarray:
    """Return ``(N,) bool``, True for rows inside the crop volume.

    points: (N,3) float, lidar frame (x forward, z up), metres.
    mode: ``"box"`` keeps max(|x|,|y|) < limit; ``"radius"`` keeps the horizontal range
        sqrt(x^2+y^2) < limit.
    limit: half-width of the box or radius of the disc, metres (> 0).
    z_limit: when given, also require |z| < z_limit (RSF's cube is ``mode="box", z_limit=limit``).
    front_only: also require x > 0 and |atan2(y, x)| < front_fov_deg / 2.
    front_fov_deg: full horizontal opening of the front wedge in degrees, in (0, 360].

    Rows with a non-finite coordinate are always False. Bounds are strict.
    """
    pts = _check_points("points", points)
    if mode not in CROP_MODES:
        raise ValueError(f"crop mode must be one of {', '.join(CROP_MODES)}, got {mode!r}")
    if not np.isfinite(limit) or limit <= 0:
        raise ValueError(f"crop limit must be a positive number of metres, got {limit!r}")
    if z_limit is not None and (not np.isfinite(z_limit) or z_limit <= 0):
        raise ValueError(f"crop z_limit must be None or a positive number of metres, got {z_limit!r}")
    if front_only and not 0.0 < front_fov_deg <= 360.0:
        raise ValueError(f"front_fov_deg must be in (0, 360], got {front_fov_deg!r}")

    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    keep = np.isfinite(pts).all(axis=1)
    with np.errstate(invalid="ignore"):
        if mode == "box":
            keep &= np.maximum(np.abs(x), np.abs(y)) < limit
        else:
            keep &= np.hypot(x, y) < limit
        if z_limit is not None:
            keep &= np.abs(z) < z_limit
        if front_only:
            keep &= x > 0
            keep &= np.abs(np.degrees(np.arctan2(y, x))) < front_fov_deg / 2.0
    return keep
