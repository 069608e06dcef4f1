"""Visibility in a scan: what the LiDAR saw along the ray to a point (a range image test).

A spinning LiDAR measures, per direction, the range to the first surface. Given where a source
point is expected to be in the target scan (for example after the ego motion, if it is static),
the target scan's range in that direction tells which of three things is true:

- ``SEEN``: the target has a return near the point's range; the hypothesis can be scored by a
  nearest-neighbour distance.
- ``FREE``: the target's rays in that direction all went clearly beyond the point: the place is
  empty in the target, so the hypothesis is contradicted (the strongest evidence of motion).
- ``OCCLUDED``: every target return around that direction is clearly in front of the point: it is
  hidden, so the target says nothing about it, and a missing neighbour is not evidence of motion.
- ``UNKNOWN``: no target return in any neighbouring direction (sky, out of range, dropouts).

Directions are binned into an azimuth x elevation image around the sensor origin; each cell keeps
the nearest and farthest return. ``FREE`` needs the nearest return of every cell in the 3x3
neighbourhood beyond the point (empty cells count as beyond), ``OCCLUDED`` needs the farthest
return of every non-empty neighbouring cell in front: both tests are conservative, so cell
quantisation near object edges gives ``SEEN`` rather than a wrong verdict.
"""

from __future__ import annotations

import numpy as np

SEEN, FREE, OCCLUDED, UNKNOWN = 0, 1, 2, 3

__all__ = ["RangeImage", "SEEN", "FREE", "OCCLUDED", "UNKNOWN"]


class RangeImage:
    """Nearest and farthest return per direction cell of one scan.

    points: (M,3) float, the scan in its sensor frame (rows with non-finite values are ignored).
    origin: (3,) the sensor position in that frame (the LiDAR mounting; (0,0,0) for KITTI,
    nuScenes, and for frames whose origin is the sensor).
    az_res_deg / el_res_deg: cell size in azimuth and elevation (degrees).
    el_range_deg: elevations covered; directions outside are UNKNOWN.
    """

    def __init__(
        self,
        points: np.ndarray,
        *,
        origin=(0.0, 0.0, 0.0),
        az_res_deg: float = 0.5,
        el_res_deg: float = 1.0,
        el_range_deg: tuple[float, float] = (-40.0, 30.0),
    ) -> None:
        from scipy.ndimage import maximum_filter, minimum_filter

        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (M, 3), got {pts.shape}")
        if az_res_deg <= 0 or el_res_deg <= 0 or el_range_deg[1] <= el_range_deg[0]:
            raise ValueError("cell sizes must be positive and el_range_deg increasing")
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.n_az = int(np.ceil(360.0 / az_res_deg))
        self.n_el = int(np.ceil((el_range_deg[1] - el_range_deg[0]) / el_res_deg))
        self.az_res, self.el_res, self.el_lo = np.radians(az_res_deg), np.radians(el_res_deg), np.radians(el_range_deg[0])
        pts = pts[np.isfinite(pts).all(axis=1)]
        cell, rng = self._cells(pts)
        ok = cell >= 0
        near = np.full(self.n_az * self.n_el, np.inf)
        far = np.full(self.n_az * self.n_el, -np.inf)
        np.minimum.at(near, cell[ok], rng[ok])
        np.maximum.at(far, cell[ok], rng[ok])
        near = near.reshape(self.n_az, self.n_el)
        far = far.reshape(self.n_az, self.n_el)
        empty = ~np.isfinite(near)
        #: (n_az, n_el) min over the 3x3 neighbourhood of the nearest return (inf where empty).
        self.near3 = minimum_filter(near, size=3, mode=("wrap", "nearest"))
        #: (n_az, n_el) max over the 3x3 neighbourhood of the farthest return (-inf where all empty).
        self.far3 = maximum_filter(far, size=3, mode=("wrap", "nearest"))
        #: (n_az, n_el) True where the whole neighbourhood is empty.
        self.empty3 = minimum_filter(empty.astype(np.uint8), size=3, mode=("wrap", "nearest")).astype(bool)

    def _cells(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = pts - self.origin
        rng = np.linalg.norm(d, axis=1)
        az = np.arctan2(d[:, 1], d[:, 0]) + np.pi
        el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
        ia = np.minimum((az / self.az_res).astype(np.int64), self.n_az - 1)
        ie = np.floor((el - self.el_lo) / self.el_res).astype(np.int64)
        cell = ia * self.n_el + ie
        cell[(ie < 0) | (ie >= self.n_el) | (rng < 1e-6)] = -1
        return cell, rng

    def classify(self, points: np.ndarray, *, margin: float = 0.3) -> np.ndarray:
        """Label each point SEEN / FREE / OCCLUDED / UNKNOWN (see the module docstring).

        points: (P,3) float in the same frame as the image's scan. margin: range tolerance (m).
        Returns (P,) uint8.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
        cell, rng = self._cells(pts)
        out = np.full(len(pts), UNKNOWN, dtype=np.uint8)
        ok = (cell >= 0) & np.isfinite(rng)
        c = cell[ok]
        r = rng[ok]
        near = self.near3.reshape(-1)[c]
        far = self.far3.reshape(-1)[c]
        empty = self.empty3.reshape(-1)[c]
        lab = np.full(len(c), SEEN, dtype=np.uint8)
        lab[near > r + margin] = FREE
        lab[(far < r - margin) & ~empty] = OCCLUDED
        lab[empty] = UNKNOWN
        out[ok] = lab
        return out
