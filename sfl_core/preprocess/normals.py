"""Unit surface normals of a point cloud, oriented towards the sensor."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .crop import _check_points


def estimate_normals(
    points: np.ndarray,
    *,
    knn: int = 30,
    radius: float | None = None,
    sensor_origin: Sequence[float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Estimate ``(N,3) float32`` unit normals with Open3D, each pointing towards the sensor.

    points: (N,3) float32 (any float accepted), lidar frame, metres; every row must be finite.
    knn: neighbours per point (Open3D KNN search); with ``radius`` it is the hybrid search's max_nn.
    radius: when given, neighbours are the (at most ``knn``) points within this many metres.
    sensor_origin: (3,) sensor position in the same frame as ``points``.

    Orientation: every returned normal n at point p satisfies dot(n, sensor_origin - p) >= 0.
    Degenerate neighbourhoods (fewer than 3 points in the cloud or within ``radius``, or a
    non-finite normal) get the unit direction from the point to the sensor instead, or +z for a
    point at the sensor itself, so no NaN is ever returned.
    """
    pts = _check_points("points", points)
    if not isinstance(knn, (int, np.integer)) or knn < 3:
        raise ValueError(f"normals knn must be an int >= 3, got {knn!r}")
    if radius is not None and (not np.isfinite(radius) or radius <= 0):
        raise ValueError(f"normals radius must be None or a positive number of metres, got {radius!r}")
    origin = np.asarray(sensor_origin, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"sensor_origin must be 3 finite numbers, got {sensor_origin!r}")
    n_bad = int(np.count_nonzero(~np.isfinite(pts).all(axis=1)))
    if n_bad:
        raise ValueError(f"points has {n_bad} rows with non-finite coordinates; drop them before estimating normals")
    if pts.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.float32)

    p64 = pts.astype(np.float64)
    to_sensor = origin - p64  # (N, 3)
    dist = np.linalg.norm(to_sensor, axis=1)
    fallback = np.zeros_like(p64)
    fallback[:, 2] = 1.0
    away = dist > 1e-9
    fallback[away] = to_sensor[away] / dist[away, None]

    if pts.shape[0] < 3:
        return fallback.astype(np.float32)

    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p64))
    if radius is None:
        param = o3d.geometry.KDTreeSearchParamKNN(int(knn))
    else:
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(knn))
    cloud.estimate_normals(param)
    normals = np.asarray(cloud.normals, dtype=np.float64).copy()  # (N, 3)

    length = np.linalg.norm(normals, axis=1)
    bad = ~np.isfinite(length) | (length < 0.5)
    if radius is not None:
        from scipy.spatial import cKDTree

        # Open3D returns a silent default of +z when a radius holds fewer than 3 points.
        counts = cKDTree(p64).query_ball_point(p64, r=float(radius), return_length=True)
        bad |= counts < 3
    good = ~bad
    normals[good] /= length[good, None]
    normals[bad] = fallback[bad]

    flip = np.einsum("ij,ij->i", normals, to_sensor) < 0
    normals[flip] *= -1.0
    return normals.astype(np.float32)
