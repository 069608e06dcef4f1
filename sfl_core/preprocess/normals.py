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
    at: np.ndarray | None = None,
) -> np.ndarray:
    """Estimate ``(N,3) float32`` unit normals, each pointing towards the sensor.

    points: (N,3) float32 (any float accepted), lidar frame, metres; every row must be finite.
    knn: neighbours per point (Open3D KNN search); with ``radius`` it is the hybrid search's max_nn.
    radius: when given, neighbours are the (at most ``knn``) points within this many metres.
    sensor_origin: (3,) sensor position in the same frame as ``points``.
    at: optional ``(M,)`` int row indices into ``points``: return ``(M,3)`` normals of just those
    rows, each still from its neighbourhood in the whole cloud. This is how a sampled cloud gets
    the normals of the dense scan without paying for every row: Open3D estimates all rows, so
    the subset is computed here instead (a scipy KD-tree and batched 3x3 eigen-decompositions,
    the same principal-component normal; the tests compare the two).

    Orientation: every returned normal n at point p satisfies dot(n, sensor_origin - p) >= 0.
    Degenerate neighbourhoods (fewer than 3 points in the cloud or within ``radius``, or a
    non-finite normal) get the unit direction from the point to the sensor instead, or +z for a
    point at the sensor itself, so no NaN is ever returned.
    """
    pts, origin = _check_normals_input(points, knn, sensor_origin)
    if radius is not None and (not np.isfinite(radius) or radius <= 0):
        raise ValueError(f"normals radius must be None or a positive number of metres, got {radius!r}")
    rows = None
    if at is not None:
        rows = np.asarray(at)
        if rows.ndim != 1 or not (np.issubdtype(rows.dtype, np.integer) or rows.size == 0):
            raise ValueError(f"normals 'at' must be a 1-D array of row indices, got shape {rows.shape}, dtype {rows.dtype}")
        rows = rows.astype(np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= pts.shape[0]):
            raise ValueError(f"normals 'at' holds row indices outside 0..{pts.shape[0] - 1}")
    if pts.shape[0] == 0 or (rows is not None and rows.size == 0):
        return np.zeros((0, 3), dtype=np.float32)

    p64 = pts.astype(np.float64)
    if rows is not None:
        return _normals_at(p64, rows, knn=int(knn), radius=radius, origin=origin)
    to_sensor = origin - p64  # (N, 3)
    fallback = _fallback(to_sensor)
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
    bad = None
    if radius is not None:
        from scipy.spatial import cKDTree

        # Open3D returns a silent default of +z when a radius holds fewer than 3 points.
        counts = cKDTree(p64).query_ball_point(p64, r=float(radius), return_length=True)
        bad = counts < 3
    return _finish(normals, to_sensor, fallback, bad)


def _check_normals_input(points, knn, sensor_origin) -> tuple[np.ndarray, np.ndarray]:
    """``(points, origin (3,) float64)`` once ``points`` is a finite (N,3) float array, ``knn`` an
    int >= 3 and ``sensor_origin`` three finite numbers; ``ValueError`` naming the problem else."""
    pts = _check_points("points", points)
    if not isinstance(knn, (int, np.integer)) or knn < 3:
        raise ValueError(f"normals knn must be an int >= 3, got {knn!r}")
    origin = np.asarray(sensor_origin, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"sensor_origin must be 3 finite numbers, got {sensor_origin!r}")
    n_bad = int(np.count_nonzero(~np.isfinite(pts).all(axis=1)))
    if n_bad:
        raise ValueError(f"points has {n_bad} rows with non-finite coordinates; drop them before estimating normals")
    return pts, origin


def _fallback(to_sensor: np.ndarray) -> np.ndarray:
    """Unit directions to the sensor (+z for a point at the sensor), ``(N,3)`` float64."""
    dist = np.linalg.norm(to_sensor, axis=1)
    fallback = np.zeros_like(to_sensor)
    fallback[:, 2] = 1.0
    away = dist > 1e-9
    fallback[away] = to_sensor[away] / dist[away, None]
    return fallback


def _finish(normals: np.ndarray, to_sensor: np.ndarray, fallback: np.ndarray, bad: np.ndarray | None) -> np.ndarray:
    """Normalise, replace degenerate rows by ``fallback`` and orient towards the sensor."""
    length = np.linalg.norm(normals, axis=1)
    bad = ~np.isfinite(length) | (length < 0.5) | (False if bad is None else bad)
    good = ~bad
    normals[good] /= length[good, None]
    normals[bad] = fallback[bad]

    flip = np.einsum("ij,ij->i", normals, to_sensor) < 0
    normals[flip] *= -1.0
    return normals.astype(np.float32)


class NormalsOnDemand:
    """The normals :func:`estimate_normals` gives with ``at`` (``knn`` neighbours, facing the
    sensor) of a fixed cloud, each row's computed the first time it is asked for: a search that
    only ever reaches a few of a large cloud's rows pays for those alone.

    Index it as the ``(N,3)`` float64 array it stands for: ``normals[idx]`` with ``idx`` an int
    array of rows (``shape`` is ``(N,3)``). points: (N,3) finite float, lidar frame, metres;
    tree: optional scipy ``cKDTree`` over exactly these points (reused, not rebuilt).
    """

    def __init__(self, points: np.ndarray, *, knn: int = 30, sensor_origin: Sequence[float] = (0.0, 0.0, 0.0),
                 tree=None) -> None:
        pts, self._origin = _check_normals_input(points, knn, sensor_origin)
        self._p64 = pts.astype(np.float64)
        self._knn = int(knn)
        if tree is None:
            from scipy.spatial import cKDTree

            tree = cKDTree(self._p64)
        self._tree = tree
        self._values = np.zeros((len(pts), 3))
        self._known = np.zeros(len(pts), bool)
        self.shape = (len(pts), 3)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        todo = np.unique(rows[~self._known[rows]])
        if len(todo):
            self._values[todo] = _normals_at(self._p64, todo, knn=self._knn, radius=None, origin=self._origin,
                                             tree=self._tree)
            self._known[todo] = True
        return self._values[rows]


def _normals_at(p64: np.ndarray, rows: np.ndarray, *, knn: int, radius: float | None, origin: np.ndarray,
                tree=None) -> np.ndarray:
    """Principal-component normals of ``p64[rows]`` from their neighbourhoods in ``p64``
    (``tree``: an optional cKDTree over ``p64``)."""
    from scipy.spatial import cKDTree

    q = p64[rows]  # (M, 3)
    to_sensor = origin - q
    fallback = _fallback(to_sensor)
    k = min(knn, p64.shape[0])
    ub = np.inf if radius is None else float(radius)
    tree = cKDTree(p64) if tree is None else tree
    dist, nbr = tree.query(q, k=k, distance_upper_bound=ub)  # (M, k), missing = len(p64)
    dist, nbr = dist.reshape(len(q), k), nbr.reshape(len(q), k)
    found = np.isfinite(dist)  # (M, k)
    count = found.sum(axis=1)
    nb = p64[np.where(found, nbr, 0)]  # (M, k, 3)
    wgt = found[..., None].astype(np.float64)
    mean = (nb * wgt).sum(axis=1) / np.maximum(count, 1)[:, None]
    centred = (nb - mean[:, None]) * wgt
    cov = np.einsum("mki,mkj->mij", centred, centred)  # (M, 3, 3)
    _, vec = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = vec[:, :, 0].copy()
    return _finish(normals, to_sensor, fallback, count < 3)
