"""What a scan saw in front of a point: returns along (about) the same sensor ray, nearer.

A visible object's outline in a scan is either its own silhouette (beyond its edge the sensor
sees farther things, or nothing) or an occlusion boundary (beyond its edge something nearer hides
it). The difference matters to motion: a short object slid along its own face shows that motion
at its silhouette ends, while a wall piece cut out by a passing car shows only the occluder's.
"""

from __future__ import annotations

import numpy as np


class RayIndex:
    """The rays of one scan from its sensor, for angular neighbour queries.

    points: (N,3) the scan's finite rows, its sensor frame, z up. sensor: (3,) the lidar's
    position in that frame.
    """

    def __init__(self, points: np.ndarray, sensor=(0.0, 0.0, 0.0)) -> None:
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        self.sensor = np.asarray(sensor, dtype=np.float64).reshape(3)
        offset = pts - self.sensor
        rng = np.linalg.norm(offset, axis=1)
        ok = np.isfinite(rng) & (rng > 1e-6)
        self.range = rng[ok]
        self._tree = cKDTree(offset[ok] / self.range[:, None]) if ok.any() else None

    def nearer_along(self, points: np.ndarray, *, angle: float, margin: float) -> np.ndarray:
        """Whether the scan has a return within ``angle`` (rad) of the ray to each of ``points
        (P,3)`` (same frame) and at least ``margin`` (m) nearer to the sensor than it, ``(P,)``."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(pts), dtype=bool)
        if self._tree is None or len(pts) == 0:
            return out
        offset = pts - self.sensor
        rng = np.linalg.norm(offset, axis=1)
        chord = 2.0 * np.sin(angle / 2.0)  # the distance between unit vectors ``angle`` apart
        hits = self._tree.query_ball_point(offset / np.maximum(rng, 1e-9)[:, None], chord)
        for i, h in enumerate(hits):
            if h:
                out[i] = bool(self.range[h].min() < rng[i] - margin)
        return out
