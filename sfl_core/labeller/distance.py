"""The labeller's distance from a moved source point to the target scan (numpy side).

The optimiser's torch data term (``optimize._pair_sq``) and this function measure the same thing,
so that the ego initialisation, the residual seeds and the optimisation agree on what "explained"
means: point-to-plane along the target normal near a surface, point-to-point away from it.
"""

from __future__ import annotations

import numpy as np

from ..ops.knn import NNIndex


def plane_residual(
    pts: np.ndarray, index: NNIndex, tgt_normals: np.ndarray, *, mix: float, tau: float, slack: float = 0.2
) -> np.ndarray:
    """Truncated NN distance of ``pts (P,3)`` to the target, ``(P,)``, as in the optimiser.

    The neighbour in xyz, then ``sqrt(along^2 + max(0, tangential - slack)^2 + mix |d|^2)``
    capped at ``tau``: point-to-plane near a surface, point-to-point away from it.
    """
    # The result is at least (|d| - slack), so a neighbour farther than tau + slack can only give
    # tau: bounding the search there changes nothing and lets the tree prune.
    _, idx = index.query(pts.astype(np.float64), distance_upper_bound=tau + slack)
    found = idx < index.n
    out = np.full(len(pts), float(tau))
    i = idx[found]
    d = pts[found] - index.target[i, :3]
    along = (d * tgt_normals[i]).sum(1)
    full = (d * d).sum(1)
    beyond = np.maximum(np.sqrt(np.maximum(full - along * along, 0.0)) - slack, 0.0)
    out[found] = np.minimum(np.sqrt(along * along + beyond * beyond + mix * full), tau)
    return out


def hidden_from_sensor(
    pts: np.ndarray, normals: np.ndarray, *, sensor, fov, min_cos: float,
    source_cos: np.ndarray | None = None, drop: float = 0.0,
) -> np.ndarray:
    """Which moved points the target's sensor cannot see, ``(P,) bool``.

    pts, normals: (P,3) moved points and their moved unit normals, target frame. A point is
    hidden when its normal faces away from ``sensor`` (3,) or meets it edge-on (cosine with the
    direction to the sensor below ``min_cos``), or when its elevation seen from the sensor lies
    outside ``fov`` = (lowest, highest) in radians, the lowest either one value or one per
    azimuth sector ``(B,)`` of ``360 / B`` degrees starting at -180 (None: no limit).
    source_cos: optional (P,) the same cosine in the source scan (the points before moving, the
    sensor there); a point then counts as turned away only when the motion lowered its cosine
    by more than ``drop`` (noisy normals on surfaces seen at grazing angles in the source stay).
    """
    cos = facing_cosine(pts, normals, sensor)
    out = cos < min_cos
    if source_cos is not None:
        out &= cos < source_cos - drop
    if fov is not None:
        lo, hi = np.asarray(fov[0], dtype=np.float64).reshape(-1), float(fov[1])
        el, az = _elevation_sector(pts - np.asarray(sensor, dtype=np.float64), len(lo))
        out |= (el < lo[az]) | (el > hi)
    return out


def vertical_fov(points: np.ndarray, sensor, *, bins: int = 360, margin_deg: float = 0.5):
    """What a scan's lidar saw, seen from ``sensor``: ``(lowest (bins,), highest)`` elevation in
    radians, the lowest per azimuth sector of ``360 / bins`` degrees (below it lie the field of
    view's edge and the ego vehicle's own shadow), each widened by ``margin_deg``. A sector
    without rows takes the lowest over all. None for fewer than 100 finite rows. This is the
    ``fov`` of :func:`hidden_from_sensor`."""
    p = points[np.isfinite(points).all(axis=1)].astype(np.float64) - np.asarray(sensor, dtype=np.float64)
    if len(p) < 100:
        return None
    el, az = _elevation_sector(p, bins)
    lo = np.full(bins, np.inf)
    np.minimum.at(lo, az, el)
    lo[~np.isfinite(lo)] = el.min()
    m = np.radians(margin_deg)
    return lo - m, float(el.max() + m)


def _elevation_sector(offset: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Elevation (rad) and azimuth sector (``bins`` sectors from -180 degrees) of offsets
    ``(P,3)`` from the sensor, ``((P,), (P,) int64)``."""
    el = np.arctan2(offset[:, 2], np.hypot(offset[:, 0], offset[:, 1]))
    az = np.floor((np.arctan2(offset[:, 1], offset[:, 0]) + np.pi) / (2 * np.pi) * bins).astype(np.int64) % bins
    return el, az


def facing_cosine(pts: np.ndarray, normals: np.ndarray, sensor) -> np.ndarray:
    """Cosine between each unit normal (P,3) and the direction from its point (P,3) to ``sensor`` (3,)."""
    ray = np.asarray(sensor, dtype=np.float64) - pts
    return (normals * ray).sum(1) / np.sqrt((ray * ray).sum(1) + 1e-9)
