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

import numpy as np

from ..ops.boxes import box_point_pairs
from ..ops.knn import NNIndex
from ..ops.planar_icp import planar_icp
from ..ops.so3 import yaw_rotation
from .config import AnchorConfig
from .distance import plane_residual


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


def _search_translation(
    pts: np.ndarray, index: NNIndex, tgt_normals: np.ndarray, half_width: float, tau: float, mix: float,
    slack: float,
) -> tuple[np.ndarray, float]:
    """Best x-y translation of ``pts (P,3)`` (already ego-warped) onto the target; coarse to fine."""
    best_t, best = np.zeros(2), np.inf
    centre = np.zeros(2)
    # Two levels; the ICP refinement that follows does the last centimetres.
    for step, half in ((0.5, half_width), (0.1, 0.4)):
        offs = np.arange(-half, half + 1e-9, step)
        grid = np.stack(np.meshgrid(offs, offs, indexing="ij"), -1).reshape(-1, 2) + centre  # (G, 2)
        moved = pts[None, :, :].repeat(len(grid), 0)
        moved[:, :, :2] += grid[:, None, :]
        cost = plane_residual(moved.reshape(-1, 3), index, tgt_normals, mix=mix, tau=tau, slack=slack)
        cost = cost.reshape(len(grid), -1).mean(axis=1)
        i = int(np.argmin(cost))
        if cost[i] < best:
            best, best_t = float(cost[i]), grid[i]
        centre = best_t
    return best_t, best


def segments(points: np.ndarray, *, eps: float, min_points: int = 3) -> np.ndarray:
    """Connected pieces of a cloud: DBSCAN labels (-1 = noise) of ``points (n,3)`` in 3-D."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros((0,), dtype=np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    return np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points), dtype=np.int64)


def fit_rectangle(points: np.ndarray, *, pad: float, min_size=(1.0, 0.8, 1.0), step_deg: float = 2.0) -> np.ndarray:
    """Bird's-eye-view rectangle that hugs ``points (P,3)``, as a box ``(7,)``.

    A LiDAR sees one or two faces of a vehicle (an L in top view), whose smallest-area rectangle
    is ambiguous (the hypotenuse fits as tightly as the legs) and whose principal axis is the
    diagonal. So headings over a quarter turn are scored by closeness: the sum over points of
    ``1 / max(distance to the nearest rectangle side, 0.05)``; the best one lies along the faces.
    The long side is the heading; extents are padded by ``pad`` and raised to ``min_size``.
    """
    xy = points[:, :2].astype(np.float64)
    angles = np.radians(np.arange(0.0, 90.0, step_deg))
    c, s = np.cos(angles), np.sin(angles)
    u = xy[:, :1] * c + xy[:, 1:] * s  # (P, A)
    v = -xy[:, :1] * s + xy[:, 1:] * c
    du = np.minimum(u - u.min(0), u.max(0) - u)
    dv = np.minimum(v - v.min(0), v.max(0) - v)
    closeness = (1.0 / np.maximum(np.minimum(du, dv), 0.05)).sum(0)
    a = int(np.argmax(closeness))
    yaw = float(angles[a])
    lo = np.array([u[:, a].min(), v[:, a].min(), points[:, 2].min()]) - pad
    hi = np.array([u[:, a].max(), v[:, a].max(), points[:, 2].max()]) + pad
    if hi[1] - lo[1] > hi[0] - lo[0]:
        # Turn a quarter so the long side is the heading: u' = v, v' = -u.
        yaw += np.pi / 2
        lo, hi = np.array([lo[1], -hi[0], lo[2]]), np.array([hi[1], -lo[0], hi[2]])
    size = hi - lo
    mid = 0.5 * (lo + hi)
    size = np.maximum(size, min_size)
    cy, sy = np.cos(yaw), np.sin(yaw)
    centre = np.array([mid[0] * cy - mid[1] * sy, mid[0] * sy + mid[1] * cy, mid[2]])
    return np.array([*centre, *size, (yaw + np.pi) % (2 * np.pi) - np.pi])


def residual_seeds(
    points: np.ndarray,
    warped: np.ndarray,
    index: NNIndex,
    config: AnchorConfig,
    *,
    tgt_normals: np.ndarray,
    tau: float,
    mix: float,
    slack: float = 0.2,
    max_points_per_seed: int = 128,
    refine: bool = True,
    ego_T: np.ndarray | None = None,
    segment_labels: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seed boxes on objects the ego motion does not explain, with their initial motion.

    Residual points (distance after the ego warp above ``config.seed_residual``) are clustered;
    each cluster is grown to the connected piece of the cloud it sits on, within
    ``config.seed_object_radius`` of the cluster (the side of a car moving along itself has no
    residual under point-to-plane distances, only its ends do, yet the whole car moves), boxed
    by the smallest-area rectangle, and given the x-y translation that best explains it.

    points: (n,3) source points (non-ground), source frame. warped: (n,3) the same points moved
    by the current ego transform. index: KD-tree over the target points; tgt_normals: their
    normals. tau: distance truncation (m); mix, slack: see :func:`plane_residual`.
    refine: refine each searched translation by a planar point-to-plane ICP (coupled yaw and
    x-y shift, :func:`~sfl_core.ops.planar_icp.planar_icp`; needs ``ego_T``).
    ego_T: (4,4) the ego transform that produced ``warped`` (to move box centres).
    segment_labels: (n,) precomputed :func:`segments` of ``points`` (computed when None).
    Returns ``boxes (S,7)`` in the source frame, ``motions (S,3)`` ([yaw, tx, ty] of each seed
    after the ego warp, about its ego-moved centre, target frame) and ``gains (S,)`` (cost
    decrease, m), largest clusters first.
    """
    d = plane_residual(warped, index, tgt_normals, mix=mix, tau=tau, slack=slack)
    hi = np.flatnonzero(d > config.seed_residual)
    empty = (np.zeros((0, 7)), np.zeros((0, 3)), np.zeros((0,)))
    if len(hi) < config.seed_min_points:
        return empty
    labels = _cluster(points[hi, :2], config.seed_cluster_eps, config.seed_min_points)
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    order = np.argsort(-counts)
    ids = ids[order][counts[order] >= config.seed_min_points][: config.max_seeds * 2]
    if len(ids) == 0:
        return empty
    seg = segments(points, eps=config.segment_eps) if segment_labels is None else segment_labels
    rng = np.random.default_rng(0)
    taken = np.zeros(len(points), bool)
    boxes, trans, gains = [], [], []
    for cid in ids:
        members = hi[labels == cid]
        if taken[members].mean() > 0.5:
            continue
        centre = points[members, :2].mean(axis=0)
        near = np.hypot(*(points[:, :2] - centre).T) < config.seed_object_radius
        pieces = np.unique(seg[members][seg[members] >= 0])
        inside = np.flatnonzero(near & np.isin(seg, pieces)) if len(pieces) else members
        inside = np.union1d(inside, members)
        if len(inside) < config.seed_min_points:
            continue
        box = fit_rectangle(points[inside], pad=0.15)
        sel = inside if len(inside) <= max_points_per_seed else rng.choice(inside, max_points_per_seed, replace=False)
        # The evidence of motion is on the residual points; the rest of the object (faces that
        # slide along themselves) costs the same whatever the motion, so the gain is measured on
        # the residual points, the search on the whole object.
        ev = members if len(members) <= max_points_per_seed else rng.choice(members, max_points_per_seed, replace=False)
        both = np.union1d(ev, sel)
        t, _ = _search_translation(warped[both].astype(np.float64), index, tgt_normals, config.seed_search, tau, mix, slack)
        motion = np.array([0.0, t[0], t[1]])
        centre = box[:3] if ego_T is None else ego_T[:3, :3] @ box[:3] + ego_T[:3, 3]

        def cost_of(m):
            R = yaw_rotation(m[0])
            moved = (warped[ev] - centre) @ R.T + centre + np.array([m[1], m[2], 0.0])
            return float(plane_residual(moved, index, tgt_normals, mix=mix, tau=tau, slack=slack).mean())

        cost = cost_of(motion)
        if refine and ego_T is not None:
            icp_rows = inside if len(inside) <= 4 * max_points_per_seed else rng.choice(inside, 4 * max_points_per_seed, replace=False)
            refined = planar_icp(warped[icp_rows], index, tgt_normals, centre=centre, init=motion)
            c2 = cost_of(refined)
            if c2 < cost:
                motion, cost = refined, c2
        base = float(d[ev].mean())
        if base - cost < config.seed_min_gain:
            continue
        taken[inside] = True
        boxes.append(box)
        trans.append(motion)
        gains.append(base - cost)
        if len(boxes) >= config.max_seeds:
            break
    if not boxes:
        return empty
    return np.asarray(boxes), np.asarray(trans), np.asarray(gains)
