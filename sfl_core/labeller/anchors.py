"""Anchor boxes: where the optimiser starts looking for moving objects.

Two sources, both ``(K,7) = [cx, cy, cz, l, w, h, yaw]`` in the source frame:

- :func:`grid_anchors`, the default layout "in accordance with the range of input points": a
  staggered grid over the crop (x every 4 m, y every 6 m, every other row shifted 3 m in y; car
  sized boxes), keeping only anchors that hold enough source points (the data-driven filter).
- :func:`residual_seeds`: boxes placed on clusters of source points that the ego motion alone does
  not explain (large nearest-neighbour residual after the ego warp), each with an initial rigid
  motion found by a coarse-to-fine translation search. Fast movers displace by a metre or more
  per scan, far outside the basin of a nearest-neighbour gradient started at zero motion; a seed
  starts the optimiser inside it.

The anchor height is relative to the ground under the sensor (``ground_z``), so one layout works
for sensors mounted high (KITTI, nuScenes) and for ego frames with their origin on the road (AV2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ops.boxes import box_point_pairs, points_in_boxes
from ..ops.knn import NNIndex


@dataclass(frozen=True)
class AnchorConfig:
    """Anchor layout and the residual seeding."""

    layout: str = "grid"
    """"grid" (staggered grid, filtered to non-empty anchors) or "none" (seeds only)."""
    x_range: tuple[float, float] = (-34.0, 34.0)
    """Grid extent along x (m): start (inclusive), stop (exclusive)."""
    y_range: tuple[float, float] = (-34.0, 34.0)
    """Grid extent along y (m)."""
    x_step: float = 4.0
    """Spacing of grid rows along x (m)."""
    y_step: float = 6.0
    """Spacing of anchors within a row along y (m)."""
    stagger: float = 3.0
    """Shift along y (m) of every other row."""
    size: tuple[float, float, float] = (4.875, 2.0, 1.875)
    """(l, w, h) of every grid anchor (m)."""
    yaw: float = 0.0
    """Heading of every grid anchor (rad); 0 puts the long side along +x, the usual road direction."""
    height_above_ground: float = 0.95
    """Anchor centre height above the ground under the sensor (m)."""
    min_points: int = 10
    """A grid anchor is kept only if it holds at least this many source points."""
    seed_residual: float = 0.15
    """Source points whose ego-warped NN distance exceeds this (m) may belong to movers."""
    seed_cluster_eps: float = 0.8
    """DBSCAN neighbourhood (m) for clustering residual points."""
    seed_min_points: int = 8
    """Minimum residual points for a cluster to become a seed."""
    seed_search: float = 2.0
    """Translation search half-width (m) for a seed's initial motion (20 m/s at 10 Hz)."""
    seed_min_gain: float = 0.03
    """A seed is kept only if its best motion lowers the truncated NN cost by this much (m)."""
    max_seeds: int = 40
    """At most this many seeds (the largest clusters first)."""
    seed_grow: float = 0.6
    """A residual cluster's box is grown by this (m) to take in the rest of its object."""


def grid_anchors(points: np.ndarray, config: AnchorConfig, *, ground_z: float) -> np.ndarray:
    """The staggered anchor grid, keeping anchors with at least ``config.min_points`` points.

    points: (n,3) float32 source points (non-ground), sensor frame, z up. ground_z: ground
    height under the sensor (m). Returns (K,7) float64.
    """
    xs = np.arange(config.x_range[0], config.x_range[1], config.x_step)
    ys = np.arange(config.y_range[0], config.y_range[1], config.y_step)
    rows = []
    for i, x in enumerate(xs):
        shift = config.stagger if i % 2 else 0.0
        for y in ys + shift:
            rows.append((x, y))
    xy = np.asarray(rows, dtype=np.float64)
    l, w, h = config.size
    boxes = np.column_stack([
        xy, np.full(len(xy), ground_z + config.height_above_ground),
        np.full(len(xy), l), np.full(len(xy), w), np.full(len(xy), h), np.full(len(xy), config.yaw),
    ])
    b, _ = box_point_pairs(points.astype(np.float64), boxes)
    counts = np.bincount(b, minlength=len(boxes))
    return boxes[counts >= config.min_points]


def _cluster(points_xy: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (-1 = noise) of 2-D points, via open3d on (x, y, 0)."""
    import open3d as o3d

    if len(points_xy) == 0:
        return np.zeros((0,), dtype=np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.column_stack([points_xy, np.zeros(len(points_xy))]).astype(np.float64)))
    return np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min(min_points, 4)), dtype=np.int64)


def _oriented_box(pts: np.ndarray, pad: float) -> np.ndarray:
    """Box around ``pts (P,3)``: heading from the principal axis in x-y, extents padded by ``pad``."""
    xy = pts[:, :2] - pts[:, :2].mean(axis=0)
    cov = xy.T @ xy / max(len(xy) - 1, 1)
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, np.argmax(evals)]
    yaw = float(np.arctan2(major[1], major[0]))
    c, s = np.cos(yaw), np.sin(yaw)
    u = pts[:, 0] * c + pts[:, 1] * s
    v = -pts[:, 0] * s + pts[:, 1] * c
    lo = np.array([u.min(), v.min(), pts[:, 2].min()]) - pad
    hi = np.array([u.max(), v.max(), pts[:, 2].max()]) + pad
    mid = 0.5 * (lo + hi)
    size = np.maximum(hi - lo, [1.0, 0.8, 1.0])
    centre = np.array([mid[0] * c - mid[1] * s, mid[0] * s + mid[1] * c, mid[2]])
    return np.array([*centre, *size, yaw])


def plane_residual(
    pts: np.ndarray, index: NNIndex, tgt_normals: np.ndarray, *, mix: float, tau: float
) -> np.ndarray:
    """Truncated mostly point-to-plane NN distance of ``pts (P,3)`` to the target, ``(P,)``.

    Same distance as the optimiser's data term (without the normal part): the neighbour in xyz,
    then ``sqrt((n . d)^2 + mix |d|^2)`` capped at ``tau``.
    """
    _, idx = index.query(pts.astype(np.float64))
    d = pts - index.target[idx, :3]
    along = (d * tgt_normals[idx]).sum(1)
    return np.minimum(np.sqrt(along * along + mix * (d * d).sum(1)), tau)


def _search_translation(
    pts: np.ndarray, index: NNIndex, tgt_normals: np.ndarray, half_width: float, tau: float, mix: float
) -> tuple[np.ndarray, float]:
    """Best x-y translation of ``pts (P,3)`` (already ego-warped) onto the target; coarse to fine."""
    best_t, best = np.zeros(2), np.inf
    centre = np.zeros(2)
    for step, half in ((0.5, half_width), (0.1, 0.4), (0.025, 0.1)):
        offs = np.arange(-half, half + 1e-9, step)
        grid = np.stack(np.meshgrid(offs, offs, indexing="ij"), -1).reshape(-1, 2) + centre  # (G, 2)
        moved = pts[None, :, :].repeat(len(grid), 0)
        moved[:, :, :2] += grid[:, None, :]
        cost = plane_residual(moved.reshape(-1, 3), index, tgt_normals, mix=mix, tau=tau)
        cost = cost.reshape(len(grid), -1).mean(axis=1)
        i = int(np.argmin(cost))
        if cost[i] < best:
            best, best_t = float(cost[i]), grid[i]
        centre = best_t
    return best_t, best


def residual_seeds(
    points: np.ndarray,
    warped: np.ndarray,
    index: NNIndex,
    config: AnchorConfig,
    *,
    tgt_normals: np.ndarray,
    tau: float,
    mix: float,
    max_points_per_seed: int = 96,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seed boxes on clusters the ego motion does not explain, with their initial motion.

    points: (n,3) source points (non-ground), source frame. warped: (n,3) the same points moved
    by the current ego transform. index: KD-tree over the target points; tgt_normals: their
    normals. tau: distance truncation (m); mix: point-to-point share (see :func:`plane_residual`).
    Returns ``boxes (S,7)`` in the source frame, ``translations (S,2)`` (x-y motion of each seed
    after the ego warp, target frame) and ``gains (S,)`` (cost decrease, m), largest clusters first.
    """
    d = plane_residual(warped, index, tgt_normals, mix=mix, tau=tau)
    hi = np.flatnonzero(d > config.seed_residual)
    empty = (np.zeros((0, 7)), np.zeros((0, 2)), np.zeros((0,)))
    if len(hi) < config.seed_min_points:
        return empty
    labels = _cluster(points[hi, :2], config.seed_cluster_eps, config.seed_min_points)
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    order = np.argsort(-counts)
    ids = ids[order][counts[order] >= config.seed_min_points][: config.max_seeds * 2]
    rng = np.random.default_rng(0)
    boxes, trans, gains = [], [], []
    for cid in ids:
        members = hi[labels == cid]
        # Grow the residual cluster to the object it sits on: every point within the padded box
        # around it, then box those points (front and back faces included, which are what pin
        # down a motion along the object's length).
        grown = _oriented_box(points[members], pad=config.seed_grow)
        inside = np.flatnonzero(points_in_boxes(points.astype(np.float64), grown[None]) == 0)
        if len(inside) < config.seed_min_points:
            continue
        box = _oriented_box(points[inside], pad=0.15)
        if len(inside) < config.seed_min_points:
            continue
        sel = inside if len(inside) <= max_points_per_seed else rng.choice(inside, max_points_per_seed, replace=False)
        base = float(d[sel].mean())
        t, cost = _search_translation(warped[sel].astype(np.float64), index, tgt_normals, config.seed_search, tau, mix)
        if base - cost < config.seed_min_gain:
            continue
        boxes.append(box)
        trans.append(t)
        gains.append(base - cost)
        if len(boxes) >= config.max_seeds:
            break
    if not boxes:
        return empty
    return np.asarray(boxes), np.asarray(trans), np.asarray(gains)
