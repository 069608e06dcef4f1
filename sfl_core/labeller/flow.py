"""From optimised boxes to a rigid flow for every row of the source scan (notes section 5).

A box is kept when its motion probability exceeds ``keep_threshold``, it holds at least
``min_points`` source points, and it survives a bird's-eye-view overlap filter after being
tightened to its points. Every non-ground finite row inside a kept box moves by that box's composed
transform (ego, then the box's motion about its centre); every other row (ground, points outside
the crop or the sample, non-kept boxes) moves by the ego motion. Rows with non-finite coordinates
get NaN flow. Because every motion is rigid the flow is defined for all rows, not only the sample.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..ops.boxes import PointTree, bev_nms, box_point_pairs, points_in_boxes, tighten_boxes
from ..ops.so3 import make_transform, yaw_rotation
from .config import KeepConfig
from .distance import facing_cosine


def box_transforms(ego_T: np.ndarray, boxes: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """Composed per-box transforms ``(K,4,4)``: ego, then yaw ``motion[:,0]`` about the ego-moved
    centre and x-y translation ``motion[:,1:3]``.

    ego_T: (4,4) source -> target. boxes: (K,7) source frame. motion: (K,3) [yaw, tx, ty].
    """
    K = len(boxes)
    c_e = boxes[:, :3] @ ego_T[:3, :3].T + ego_T[:3, 3]  # (K, 3)
    Rz = yaw_rotation(motion[:, 0]) if K else np.zeros((0, 3, 3))
    shift = np.column_stack([motion[:, 1:3], np.zeros(K)]) if K else np.zeros((0, 3))
    t = c_e - np.einsum("kij,kj->ki", Rz, c_e) + shift
    local = make_transform(Rz, t) if K else np.zeros((0, 4, 4))
    return local @ ego_T if K else local


def observed_motion(
    points: np.ndarray,
    normals: np.ndarray,
    boxes: np.ndarray,
    box_T: np.ndarray,
    ego_T: np.ndarray,
    cost: Callable[[np.ndarray], np.ndarray],
    *,
    step: float,
    min_rise: float,
    min_mean_rise: float = np.inf,
    max_points: int = 256,
    min_rows: int = 1,
    hidden: Callable[..., np.ndarray] | None = None,
    hidden_cost: float = 0.25,
    sensor: tuple[float, float, float] = (0.0, 0.0, 0.0),
    margin: float = 0.0,
) -> np.ndarray:
    """Each box's x-y motion restricted to the directions the scans can observe, ``(K,2)``.

    The motion of a box is observable along a direction when moving its points a little that way
    (``step`` metres, both senses) makes them fit the target clearly worse: the summed ``cost``
    over its points rises by at least ``min_rise`` metres, or by ``min_mean_rise`` per point
    (far objects have few points, each of them telling; but a mean over fewer than ``min_rows``
    points is noise, so those need the summed rise). A wall, or a car seen only from the
    side, slides along itself for free except where its ends show: the test measures exactly
    that, ends and all. The directions tested are the principal directions of the points'
    normals in x-y (across and along a face); the motion relative to the ego (target frame) keeps
    only its components along observable directions, the rest is a guess and is dropped. Boxes
    with fewer than 5 points get zero motion.

    points, normals: (n,3) sampled source points and their unit normals. boxes: (K,7) source frame. box_T: (K,4,4) composed
    transforms; ego_T: (4,4). cost: maps moved points (P,3) (target frame) to distances (P,).
    hidden: optional ``(moved points (P,3), moved normals (P,3), source_cos=(P,)) -> (P,) bool``,
    the points the target's sensor cannot see
    (:func:`~sfl_core.labeller.distance.hidden_from_sensor`; ``source_cos`` is their
    :func:`~sfl_core.labeller.distance.facing_cosine` towards ``sensor`` in the source); those
    cost the smaller of ``hidden_cost`` and their cost under the ego motion, as in the optimiser.
    margin: a box's points are those inside it grown by this (m): the optimiser's boxes shrink
    towards the points that show motion and can end a few centimetres off a face that holds
    the rest.
    """
    K = len(boxes)
    out = np.zeros((K, 2))
    pb = points_in_boxes(points.astype(np.float64), boxes, margin=margin)
    rng = np.random.default_rng(0)
    for k in np.unique(pb[pb >= 0]):
        rows = np.flatnonzero(pb == k)
        if len(rows) < 5:
            continue
        n_rows = len(rows)
        if n_rows > max_points:
            rows = rng.choice(rows, max_points, replace=False)
        # Sums over a subsample stand for the whole box: scale them back up.
        scale = n_rows / len(rows)
        T = box_T[k]
        src = points[rows].astype(np.float64)
        moved = src @ T[:3, :3].T + T[:3, 3]
        if hidden is None:
            def seen(m):
                return float(cost(m).sum())
        else:
            unseen = np.minimum(cost(src @ ego_T[:3, :3].T + ego_T[:3, 3]), hidden_cost)
            src_normals = normals[rows].astype(np.float64)
            moved_normals = src_normals @ T[:3, :3].T
            was = facing_cosine(src, src_normals, sensor)

            def seen(m):
                return float(np.where(hidden(m, moved_normals, source_cos=was), unseen, cost(m)).sum())
        base = seen(moved)
        # Relative motion of the box centre in the target frame.
        c = boxes[k, :3]
        rel = (T[:3, :3] @ c + T[:3, 3]) - (ego_T[:3, :3] @ c + ego_T[:3, 3])
        n = normals[rows, :2].astype(np.float64) @ ego_T[:2, :2].T
        _, axes = np.linalg.eigh(n.T @ n)  # columns: principal directions of the normals, x-y
        for u in axes.T:
            comp = float(u @ rel[:2])
            shift = np.array([u[0], u[1], 0.0]) * step
            rise = min(seen(moved + shift), seen(moved - shift)) - base
            if rise * scale >= min_rise or (len(rows) >= min_rows and rise >= min_mean_rise * len(rows)):
                out[k] += u * comp
    return out


def structure_share(points: np.ndarray, segment: np.ndarray, boxes: np.ndarray, *, max_extent: float) -> np.ndarray:
    """Share of each box's points that belong to large connected structures, ``(K,)``.

    A piece of the cloud (``segment`` label) whose bird's-eye-view bounding-box diagonal exceeds
    ``max_extent`` metres (a building front, a wall, a hedge) is not a vehicle; a box whose points
    are mostly such pieces is matching repeated structure, not following an object.
    points: (n,3) sampled source points, segment: (n,) labels (-1 = noise), boxes: (K,7).
    """
    K = len(boxes)
    out = np.zeros(K)
    ok = segment >= 0
    if not ok.any() or K == 0:
        return out
    ids = segment[ok]
    n_ids = int(ids.max()) + 1
    lo = np.full((n_ids, 2), np.inf)
    hi = np.full((n_ids, 2), -np.inf)
    np.minimum.at(lo, ids, points[ok, :2])
    np.maximum.at(hi, ids, points[ok, :2])
    large = np.linalg.norm(hi - lo, axis=1) > max_extent  # (n_ids,)
    in_large = np.zeros(len(points), bool)
    in_large[ok] = large[ids]
    pb = points_in_boxes(points.astype(np.float64), boxes)
    for k in np.unique(pb[pb >= 0]):
        out[k] = in_large[pb == k].mean()
    return out


def vertical_offsets(
    points: np.ndarray, boxes: np.ndarray, box_T: np.ndarray, kept: np.ndarray, index, tgt_normals: np.ndarray,
    *, distances: tuple[float, ...] = (0.3, 0.15), iterations: int = 5, max_offset: float = 0.3,
    min_support: float = 5.0,
) -> np.ndarray:
    """Vertical shift (m, target frame) that each kept box's points need on top of ``box_T``, ``(K,)``.

    The box motion is a yaw and an x-y shift after the ego motion, but a vehicle on a grade, or
    a road that bends up or down, also rises or sinks relative to the sensor: a few centimetres per
    scan, which every point of the box carries into its flow error. The shift is the robust
    point-to-plane least-squares fit of a single offset along z (Tukey weights of width half the
    correspondence distance, the stages of ``distances``), so it is measured by the surfaces that
    face up or down (roof, bonnet, boot) and is zero where there are none: a box whose summed
    weight of ``n_z^2`` stays below ``min_support`` keeps no shift.

    points: (n,3) sampled source points, source frame. boxes: (K,7); box_T: (K,4,4) composed
    transforms; kept: (K,) bool. index: KD-tree over the target points; tgt_normals: their normals.
    """
    K = len(boxes)
    out = np.zeros(K)
    if not kept.any():
        return out
    pb = points_in_boxes(points.astype(np.float64), boxes)
    tgt = index.target[:, :3]
    for k in np.flatnonzero(kept):
        rows = np.flatnonzero(pb == k)
        if len(rows) < 5:
            continue
        T = box_T[k]
        moved = points[rows].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        tz = 0.0
        for dist in distances:
            kw = dist / 2.0
            for _ in range(iterations):
                y = moved + np.array([0.0, 0.0, tz])
                _, idx = index.query(y, distance_upper_bound=dist)
                ok = idx < index.n
                if ok.sum() < 5:
                    break
                n = tgt_normals[idx[ok]]
                r = ((y[ok] - tgt[idx[ok]]) * n).sum(1)
                w = np.where(np.abs(r) < kw, (1.0 - (r / kw) ** 2) ** 2, 0.0)
                support = float((w * n[:, 2] ** 2).sum())
                if support < min_support:
                    break
                step = -float((w * n[:, 2] * r).sum()) / support
                tz = float(np.clip(tz + step, -max_offset, max_offset))
                if abs(step) < 1e-4:
                    break
        out[k] = tz
    return out


def ground_rises(
    boxes: np.ndarray, box_T: np.ndarray, ego_T: np.ndarray, kept: np.ndarray, ground_points: np.ndarray,
    *, radius: float = 6.0, min_points: int = 30,
) -> np.ndarray:
    """How far (m) each kept box rises with the ground it drives on, relative to the ego motion, ``(K,)``.

    A vehicle rides on the road: when it moves by ``d`` (x-y, relative to the ego motion) over a
    road of gradient ``g``, it rises by ``g . d`` in the sensor frame, which its box motion (a yaw
    and an x-y shift after the ego) cannot express. The gradient is a least-squares plane through
    the target's ground rows within ``radius`` metres of the box's two positions (the road around
    a vehicle is visible even where the vehicle hides it); fewer than ``min_points`` rows there
    give no rise.

    boxes: (K,7) source frame; box_T: (K,4,4) composed transforms; ego_T: (4,4); kept: (K,) bool.
    ground_points: (G,3) the target scan's ground rows, target frame.
    """
    K = len(boxes)
    out = np.zeros(K)
    if not kept.any() or len(ground_points) < min_points:
        return out
    g = ground_points.astype(np.float64)
    for k in np.flatnonzero(kept):
        c = np.append(boxes[k, :3], 1.0)
        at_ego = (ego_T @ c)[:3]
        at_box = (box_T[k] @ c)[:3]
        mid = 0.5 * (at_ego[:2] + at_box[:2])
        reach = radius + 0.5 * float(np.linalg.norm(at_box[:2] - at_ego[:2]))
        near = g[np.hypot(g[:, 0] - mid[0], g[:, 1] - mid[1]) < reach]
        if len(near) < min_points:
            continue
        A = np.column_stack([near[:, 0] - mid[0], near[:, 1] - mid[1], np.ones(len(near))])
        coef = np.linalg.lstsq(A, near[:, 2], rcond=None)[0]
        for _ in range(2):  # drop rows far off the plane (kerbs, ground-fit leftovers), refit
            keep = np.abs(A @ coef - near[:, 2]) < 0.15
            if keep.sum() < min_points:
                break
            coef = np.linalg.lstsq(A[keep], near[keep, 2], rcond=None)[0]
        out[k] = float(coef[:2] @ (at_box[:2] - at_ego[:2]))
    return out


def _faces_across(points: np.ndarray, rows: np.ndarray, direction: np.ndarray, *, radius: float = 0.5,
                  knn: int = 16, min_planarity: float = 0.1, min_cos: float = 0.7) -> np.ndarray:
    """Which of ``points[rows]`` lie on a surface facing along ``direction``, ``(R,) bool``.

    points (N,3) source frame; rows (R,) int; direction (3,) unit. A row counts when its
    neighbourhood (at most ``knn`` rows of ``points`` within ``radius`` m) spreads in two
    directions (middle / largest eigenvalue of its covariance at least ``min_planarity``: a
    single scan line, which has no defined normal, does not count) and that surface's normal is
    within ``acos(min_cos)`` of ``direction`` (either sign).
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    dist, idx = tree.query(points[rows], k=min(knn, len(points)), distance_upper_bound=radius)
    found = np.isfinite(dist)
    idx = np.where(found, idx, 0)
    nb = points[idx]  # (R,k,3)
    w = found[..., None].astype(np.float64)
    n = np.maximum(w.sum(1), 1.0)
    mean = (nb * w).sum(1) / n
    d = (nb - mean[:, None]) * w
    cov = np.einsum("rki,rkj->rij", d, d) / n[..., None]
    val, vec = np.linalg.eigh(cov)
    planar = (val[:, 1] >= min_planarity * np.maximum(val[:, 2], 1e-12)) & (found.sum(1) >= 5)
    return planar & (np.abs(vec[:, :, 0] @ direction) >= min_cos)


def complete_boxes(
    points: np.ndarray, boxes: np.ndarray, kept: np.ndarray, *,
    eps: float, min_share: float, max_size: tuple[float, float, float], headings: np.ndarray | None = None,
    margin: float = 0.3, reach: float = 3.0, min_points: int = 3,
    box_T: np.ndarray | None = None, ego_T: np.ndarray | None = None,
    cost: Callable[[np.ndarray], np.ndarray] | None = None, min_gain: float = 0.05, max_probe: int = 128,
    extend_length: float = 0.0, extend_tolerance: float = 0.02, face_share: float = 0.2, band: float = 0.2,
    sensor_xy: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Grow each kept box over the connected pieces of the full-resolution cloud it mostly holds, ``(K,7)``.

    A box fitted on motion evidence covers the faces that show the motion (a car's rear face),
    not the faces that slide along themselves (its sides and roof), yet the whole object moves;
    and a box fitted on a sample misses the object's extreme rows. So the non-ground rows within
    ``reach`` metres of the box are split into connected pieces (DBSCAN, ``eps`` m, at full
    resolution, where a vehicle is one piece), and every piece with at least ``min_share`` of
    its rows inside the box (grown by ``margin``) is merged in, unless the result would exceed
    ``max_size`` (l, w, h), which keeps walls and hedges out.

    points: (N,3) full-resolution non-ground source rows (finite), source frame, z up.
    boxes: (K,7) source frame; kept: (K,) bool (only kept boxes are grown).
    headings: optional (K,) yaw (rad) to measure the grown extents along (e.g. the direction a
    box moves, which for a vehicle is its length, where the fitted heading of one visible face
    can be a quarter turn off); NaN or None keeps the box's own yaw.
    box_T, ego_T, cost: when given, a nearby piece that lies mostly outside the box also joins
    when it moves with the box: its mean ``cost`` (distance to the target, ``(P,3) -> (P,)``)
    under the box's transform ``box_T[k]`` is at least ``min_gain`` metres below that under the
    ego transform (a vehicle's far half, split from its near half by a gap in the scan, is
    explained by the same motion; a static neighbour is not). At most ``max_probe`` rows of a
    piece are scored.
    extend_length: with ``headings``, ``box_T``, ``ego_T`` and ``cost``, a box still shorter
    than this (m) along its heading also takes the rows beyond its far end (the end away from
    ``sensor_xy``, the sensor's x-y in the source frame), within ``band`` m of its width and
    height, up to ``extend_length`` from its near end. Those are the sides and roof of a vehicle
    seen from one end: they slide along themselves, and the lidar hits them at the same ranges
    in both scans whether the vehicle moves or not, so no distance to the target tells its
    motion there (the ego motion even fits them better). What can contradict the motion is a
    face across it, e.g. a static object ahead: when at least ``face_share`` of those rows lie
    on planar surfaces facing along the heading (:func:`_faces_across`), they join only if the
    box's transform fits those faces no worse than ``extend_tolerance`` m beyond the ego's.
    Returns the grown boxes (the others unchanged).
    """
    import open3d as o3d

    out = boxes.copy()
    if not kept.any() or len(points) == 0:
        return out
    p64 = points.astype(np.float64)
    for k in np.flatnonzero(kept):
        b = boxes[k]
        radius = 0.5 * float(np.hypot(b[3], b[4])) + reach
        zlo, zhi = b[2] - b[5] / 2 - 0.5, b[2] + b[5] / 2 + 0.5
        near = np.flatnonzero((np.hypot(p64[:, 0] - b[0], p64[:, 1] - b[1]) < radius)
                              & (p64[:, 2] > zlo) & (p64[:, 2] < zhi))
        if len(near) < min_points:
            continue
        region = p64[near]
        inside = points_in_boxes(region, b[None], margin=margin) == 0
        if not inside.any():
            continue
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(region))
        lab = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points), dtype=np.int64)
        take = inside.copy()
        ids = np.unique(lab[inside & (lab >= 0)])
        for sid in ids.tolist():
            piece = lab == sid
            if (piece & inside).sum() >= min_share * piece.sum():
                take |= piece
        if cost is not None and box_T is not None and ego_T is not None:
            rng = np.random.default_rng(0)
            for sid in np.unique(lab[(lab >= 0) & ~take]).tolist():
                rows = np.flatnonzero(lab == sid)
                if len(rows) < 5:
                    continue
                if len(rows) > max_probe:
                    rows = rng.choice(rows, max_probe, replace=False)
                q = region[rows]
                as_box = float(cost(q @ box_T[k][:3, :3].T + box_T[k][:3, 3]).mean())
                as_ego = float(cost(q @ ego_T[:3, :3].T + ego_T[:3, 3]).mean())
                if as_ego - as_box >= min_gain:
                    take |= lab == sid
        moving = headings is not None and np.isfinite(headings[k])
        yaw = float(headings[k]) if moving else b[6]
        c, s_ = np.cos(yaw), np.sin(yaw)
        d = region - b[:3]
        q_all = np.stack([c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
        q = q_all[take]
        lo, hi = q.min(0), q.max(0)
        if (moving and extend_length > 0 and hi[0] - lo[0] < extend_length and cost is not None
                and box_T is not None and ego_T is not None):
            # The sides and roof beyond the far end (see the docstring).
            away = float(np.dot([c, s_], b[:2] - np.asarray(sensor_xy)))
            zone = ((q_all[:, 1] > lo[1] - band) & (q_all[:, 1] < hi[1] + band)
                    & (q_all[:, 2] > lo[2] - band) & (q_all[:, 2] < hi[2] + band) & ~take)
            if away >= 0:
                zone &= (q_all[:, 0] > hi[0]) & (q_all[:, 0] <= lo[0] + extend_length)
            else:
                zone &= (q_all[:, 0] < lo[0]) & (q_all[:, 0] >= hi[0] - extend_length)
            rows = np.flatnonzero(zone)
            if len(rows) >= min_points:
                faces = rows[_faces_across(region, rows, np.array([c, s_, 0.0]))]
                ok = True
                if len(faces) >= max(min_points, face_share * len(rows)):
                    if len(faces) > max_probe:
                        faces = np.random.default_rng(1).choice(faces, max_probe, replace=False)
                    qq = region[faces]
                    as_box = float(cost(qq @ box_T[k][:3, :3].T + box_T[k][:3, 3]).mean())
                    as_ego = float(cost(qq @ ego_T[:3, :3].T + ego_T[:3, 3]).mean())
                    ok = as_box <= as_ego + extend_tolerance
                if ok:
                    take[rows] = True
                    q = q_all[take]
                    lo, hi = q.min(0), q.max(0)
        size = hi - lo
        if np.any(size > np.asarray(max_size)):
            continue
        mid = 0.5 * (lo + hi)
        out[k, :3] = b[:3] + np.array([c * mid[0] - s_ * mid[1], s_ * mid[0] + c * mid[1], mid[2]])
        out[k, 3:6] = np.maximum(size, 0.3)
        out[k, 6] = (yaw + np.pi) % (2 * np.pi) - np.pi
    return out


def select_boxes(
    points: np.ndarray | PointTree, boxes: np.ndarray, motion_prob: np.ndarray, config: KeepConfig,
    *, observed: np.ndarray | None = None, structure: np.ndarray | None = None,
    only: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decide which boxes are kept; return ``(kept (K,) bool, tightened boxes (K,7), counts (K,))``.

    points: (N,3) finite non-ground source points at full resolution, source frame (or a
    :class:`~sfl_core.ops.boxes.PointTree` over them, shared between calls).
    observed: optional (K,2) output of :func:`observed_motion`; boxes whose observed motion is
    shorter than ``config.min_observed_motion`` are not kept.
    structure: optional (K,) output of :func:`structure_share`; boxes above
    ``config.max_structure_share`` are not kept.
    only: optional (K,) bool, the boxes allowed to be kept at all (e.g. re-tightening the kept
    boxes after completion: the others must not compete for their points again).
    Counts are the points inside each (untightened) box, each point going to the nearest box
    centre.
    """
    K = len(boxes)
    if K == 0:
        return np.zeros(0, bool), boxes.copy(), np.zeros(0, np.int64)
    cloud = points if isinstance(points, PointTree) else PointTree(points)
    pts = cloud.points
    pb = points_in_boxes(cloud, boxes)
    counts = np.bincount(pb[pb >= 0], minlength=K)
    cand = (motion_prob > config.keep_threshold) & (counts >= config.min_points)
    if observed is not None:
        cand &= np.linalg.norm(observed, axis=1) >= config.min_observed_motion
    if structure is not None:
        cand &= structure <= config.max_structure_share
    if only is not None:
        cand &= only
    tight = tighten_boxes(pts, pb, boxes, min_size=config.min_size)
    kept = np.zeros(K, bool)
    idx = np.flatnonzero(cand)
    if len(idx):
        # Candidates are tightened among themselves (other boxes do not compete for points),
        # over the points within ``tighten_margin`` of them, so that a box fitted on a sample
        # takes in the full-resolution points along its faces.
        local = points_in_boxes(cloud, boxes[idx], margin=config.tighten_margin)
        tight[idx] = tighten_boxes(pts, local, boxes[idx], min_size=config.min_size)
        keep = bev_nms(tight[idx], motion_prob[idx], config.nms_iou)
        kept[idx[keep]] = True
        if len(keep) < len(idx):
            # The boxes NMS dropped competed for points in that tightening: tighten the kept
            # ones again among themselves, or a survivor stays shrunk to its share.
            kidx = idx[keep]
            local = points_in_boxes(cloud, boxes[kidx], margin=config.tighten_margin)
            tight[kidx] = tighten_boxes(pts, local, boxes[kidx], min_size=config.min_size)
    return kept, tight, counts


def assign_points(
    points: np.ndarray, valid: np.ndarray, ground: np.ndarray, boxes: np.ndarray, kept: np.ndarray,
    *, margin: float, ground_reach: float = 0.0,
    box_T: np.ndarray | None = None, cost: Callable[[np.ndarray], np.ndarray] | None = None,
    min_gain: float = 0.02,
) -> np.ndarray:
    """Kept box index for every row (-1 = ego only). points (N,3), valid/ground (N,) bool.

    Non-ground rows inside a kept box (grown by ``margin``) take that box. Ground rows take it
    only within ``ground_reach`` (m) below the box's bottom, which is where a ground fit's
    tolerance band puts a vehicle's lowest points (bumpers, tyres); the road itself under a
    vehicle is hidden from the sensor, so little true ground lies there.

    A row inside several kept boxes takes the one whose centre is nearest, or, when ``box_T``
    (K,4,4) and ``cost`` (distance to the target, ``(P,3) -> (P,)``) are given, the one whose
    transform fits it best, by at least ``min_gain`` metres (two neighbouring vehicles' boxes
    can overlap at their facing corners, where the nearest centre is often the wrong one).
    """
    out = np.full(len(points), -1, dtype=np.int64)
    kidx = np.flatnonzero(kept)
    if len(kidx) == 0:
        return out
    reach = boxes[kidx].copy()
    reach[:, 2] -= ground_reach / 2
    reach[:, 5] += ground_reach
    rows = np.flatnonzero(valid)
    if len(rows) == 0:
        return out
    cloud = PointTree(points[rows])
    local = points_in_boxes(cloud, reach, margin=margin)
    inside = points_in_boxes(cloud, boxes[kidx], margin=margin)
    local = np.where(ground[rows], local, inside)
    if box_T is not None and cost is not None and len(kidx) > 1:
        pb, pp = box_point_pairs(cloud, boxes[kidx], margin=margin)
        many = np.bincount(pp, minlength=len(rows)) > 1
        sel = many[pp] & ~ground[rows][pp]
        if sel.any():
            pb, pp = pb[sel], pp[sel]
            T = box_T[kidx[pb]]
            q = points[rows[pp]].astype(np.float64)
            fit = cost(np.einsum("pij,pj->pi", T[:, :3, :3], q) + T[:, :3, 3])
            # For each contested row: the best-fitting box, and the fit of the current choice.
            order = np.lexsort((fit, pp))
            pb, pp, fit = pb[order], pp[order], fit[order]
            first = np.ones(len(pp), bool)
            first[1:] = pp[1:] != pp[:-1]
            best_b, best_fit, row = pb[first], fit[first], pp[first]
            current = np.full(len(rows), np.inf)
            mine = pb == local[pp]
            current[pp[mine]] = fit[mine]
            switch = current[row] - best_fit >= min_gain
            local[row[switch]] = best_b[switch]
    hit = local >= 0
    out[rows[hit]] = kidx[local[hit]]
    return out


def rigid_flow(points: np.ndarray, valid: np.ndarray, ego_T: np.ndarray, box_T: np.ndarray,
               point_box: np.ndarray) -> np.ndarray:
    """Flow (N,3) float32 for every row: ``T @ p - p`` with T the row's box transform or ``ego_T``.

    Non-finite rows get NaN. Computed in float64.
    """
    p = points.astype(np.float64)
    out = np.full(p.shape, np.nan)
    v = valid & (point_box < 0)
    out[v] = p[v] @ ego_T[:3, :3].T + ego_T[:3, 3] - p[v]
    moved = valid & (point_box >= 0)
    if moved.any():
        T = box_T[point_box[moved]]  # (M, 4, 4)
        pm = p[moved]
        out[moved] = np.einsum("mij,mj->mi", T[:, :3, :3], pm) + T[:, :3, 3] - pm
    return out.astype(np.float32)
