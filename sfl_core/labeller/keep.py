"""Which optimised boxes move their points, how far they reach, and which rows they take.

:func:`keep_boxes` is the step: it measures each box's observable motion
(:func:`observed_motion`) and how much of it is large structure (:func:`structure_share`),
keeps and tightens the boxes that pass (:func:`select_boxes`), grows the kept ones over the
object they sit on (:func:`complete_boxes`), tightens them again, and gives every row of the
source file its kept box or none (:func:`assign_points`). Its settings are
:class:`~sfl_core.labeller.config.KeepConfig`.

A box is kept when its motion probability exceeds ``keep_threshold``, it holds at least
``min_points`` source points, its motion along the directions the scans can observe is at least
``min_observed_motion``, at most ``max_structure_share`` of its points are large structure, and
it survives a bird's-eye-view overlap filter after being tightened to its points.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..frames import apply_row_transforms, apply_transform
from ..ops.boxes import PointTree, bev_nms, box_point_pairs, points_in_boxes, points_to_box_frame, tighten_boxes
from .config import KeepConfig
from .distance import facing_cosine
from .flow import box_transforms

if TYPE_CHECKING:
    from .optimize import OptimizeResult


@dataclass(frozen=True, eq=False)
class KeptBoxes:
    """What :func:`keep_boxes` decided, over the K optimised boxes and the N rows of the source file."""

    kept: np.ndarray
    """(K,) bool: the boxes that move their points."""
    boxes: np.ndarray
    """(K,7) source frame: the kept boxes tightened to their rows after completion, the others
    tightened to the rows inside them."""
    counts: np.ndarray
    """(K,) int: full-resolution non-ground rows inside each optimised (untightened) box."""
    motion: np.ndarray
    """(K,3) [yaw, tx, ty]: the optimised motion with its x-y shift restricted to the directions
    the scans can observe (target frame, relative to the ego motion)."""
    box_T: np.ndarray
    """(K,4,4) composed transforms (ego, then ``motion`` about the ego-moved centre)."""
    point_box: np.ndarray
    """(N,) int64: the kept box that moves each row, -1 = the ego motion alone."""


def keep_boxes(
    optimised: "OptimizeResult",
    config: KeepConfig,
    *,
    points: np.ndarray,
    finite: np.ndarray,
    ground: np.ndarray,
    crop: np.ndarray,
    sample: np.ndarray,
    sample_normals: np.ndarray,
    segments: np.ndarray,
    cost: Callable[..., np.ndarray],
    hidden: Callable[..., np.ndarray] | None = None,
    hidden_cost: float = 0.25,
    sensor: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> KeptBoxes:
    """Decide which of the optimiser's boxes move their points, and the rows each one takes.

    optimised: the optimiser's boxes (K,7), motions (K,3), motion probabilities (K,) and ego
    transform (4,4), source frame.
    points: (N,3) every row of the source file, sensor frame, z up; finite: (N,) bool its finite
    valid rows; ground: (N,) bool the rows the ground fit took; crop: (N,) bool the finite rows
    whose non-ground points the box queries count (tightening, completion).
    sample, sample_normals: (n,3) the optimiser's source sample and its unit normals; segments:
    (n,) their connected pieces (:func:`~sfl_core.labeller.anchors.segments`).
    cost: the labeller's distance to the target, ``(P,3) target frame -> (P,)``, taking a
    ``slack=`` keyword (the observability test uses ``config.observe_slack``).
    hidden, hidden_cost: the optimiser's test for points a motion hides from the target's sensor
    (see :func:`observed_motion`) and what they cost; None when the optimiser has none.
    sensor: (3,) the lidar's position in the source frame.
    """
    ego_T = optimised.ego_T
    rows = points[crop & ~ground]
    box_T0 = box_transforms(ego_T, optimised.boxes, optimised.motion)
    probe_cost = cost if config.observe_slack is None else partial(cost, slack=config.observe_slack)
    probe_hidden = hidden if config.observe_hidden else None
    # Once per margin; each box keeps the longest observable motion any of them finds.
    observed = np.zeros((len(optimised.boxes), 2))
    for margin in config.observe_margins:
        seen = observed_motion(sample, sample_normals, optimised.boxes, box_T0, ego_T, probe_cost,
                               step=config.observe_step, min_rise=config.observe_rise,
                               min_mean_rise=config.observe_mean_rise, min_rows=config.observe_min_rows,
                               hidden=probe_hidden, hidden_cost=hidden_cost, sensor=sensor, margin=margin)
        longer = np.linalg.norm(seen, axis=1) > np.linalg.norm(observed, axis=1)
        observed[longer] = seen[longer]
    structure = structure_share(sample, segments, optimised.boxes, max_extent=config.structure_extent)
    tree = PointTree(rows)  # shared by the box queries on these rows
    kept, tight, counts = select_boxes(tree, optimised.boxes, optimised.motion_prob, config, observed=observed,
                                       structure=structure)
    motion = optimised.motion.copy()
    motion[:, 1:3] = observed
    # A moving box's length lies along its motion (source frame: undo the ego rotation).
    speed = np.linalg.norm(observed, axis=1)
    ego_yaw = float(np.arctan2(ego_T[1, 0], ego_T[0, 0]))
    headings = np.where(speed >= config.min_observed_motion,
                        np.arctan2(observed[:, 1], observed[:, 0]) - ego_yaw, np.nan)
    box_T = box_transforms(ego_T, optimised.boxes, motion)
    grown = complete_boxes(rows, optimised.boxes, kept, config, headings=headings, box_T=box_T, ego_T=ego_T,
                           cost=cost, sensor_xy=(sensor[0], sensor[1]))
    if kept.any():
        _, retight, _ = select_boxes(tree, grown, optimised.motion_prob, config, observed=observed,
                                     structure=structure, only=kept)
        tight[kept] = retight[kept]
    point_box = assign_points(points, finite, ground, tight, kept, margin=config.assign_margin,
                              ground_reach=config.ground_reach, box_T=box_T, cost=cost)
    return KeptBoxes(kept=kept, boxes=tight, counts=counts, motion=motion, box_T=box_T, point_box=point_box)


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

    points, normals: (n,3) sampled source points and their unit normals, source frame. boxes:
    (K,7) source frame. box_T: (K,4,4) composed transforms; ego_T: (4,4). cost: maps moved points
    (P,3) (target frame) to distances (P,).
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
        moved = apply_transform(T, src)
        if hidden is None:
            def seen(m):
                return float(cost(m).sum())
        else:
            unseen = np.minimum(cost(apply_transform(ego_T, src)), hidden_cost)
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
    points: np.ndarray, boxes: np.ndarray, kept: np.ndarray, config: KeepConfig, *,
    headings: np.ndarray | None = None, box_T: np.ndarray | None = None, ego_T: np.ndarray | None = None,
    cost: Callable[[np.ndarray], np.ndarray] | None = None, sensor_xy: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Grow each kept box over the connected pieces of the full-resolution cloud it mostly holds, ``(K,7)``.

    A box fitted on motion evidence covers the faces that show the motion (a car's rear face),
    not the faces that slide along themselves (its sides and roof), yet the whole object moves;
    and a box fitted on a sample misses the object's extreme rows. So the non-ground rows within
    ``config.complete_reach`` metres of the box are split into connected pieces (DBSCAN,
    ``complete_eps`` m and ``complete_min_points``, at full resolution, where a vehicle is one
    piece), and every piece with at least ``complete_share`` of its rows inside the box (grown
    by ``complete_margin``) is merged in, unless the result would exceed ``max_size`` (l, w, h),
    which keeps walls and hedges out.

    points: (N,3) full-resolution non-ground source rows (finite), source frame, z up.
    boxes: (K,7) source frame; kept: (K,) bool (only kept boxes are grown).
    headings: optional (K,) yaw (rad) to measure the grown extents along (e.g. the direction a
    box moves, which for a vehicle is its length, where the fitted heading of one visible face
    can be a quarter turn off); NaN or None keeps the box's own yaw.
    box_T, ego_T, cost: when given and ``config.complete_by_motion``, a nearby piece that lies
    mostly outside the box also joins when it moves with the box: its mean ``cost`` (distance to
    the target, ``(P,3) -> (P,)``) under the box's transform ``box_T[k]`` is at least
    ``complete_min_gain`` metres below that under the ego transform (a vehicle's far half, split
    from its near half by a gap in the scan, is explained by the same motion; a static neighbour
    is not). At most ``complete_max_probe`` rows of a piece are scored.
    With ``headings`` and those three, a box still shorter than ``complete_length`` (m) along
    its heading also takes the rows beyond its far end (the end away from ``sensor_xy``, the
    sensor's x-y in the source frame), within ``complete_band`` m of its width and height, up to
    ``complete_length`` from its near end. Those are the sides and roof of a vehicle seen from
    one end: they slide along themselves, and the lidar hits them at the same ranges in both
    scans whether the vehicle moves or not, so no distance to the target tells its motion there
    (the ego motion even fits them better). What can contradict the motion is a face across it,
    e.g. a static object ahead: when at least ``complete_face_share`` of those rows lie on
    planar surfaces facing along the heading (:func:`_faces_across`), they join only if the
    box's transform fits those faces no worse than ``complete_extend_tolerance`` m beyond the
    ego's. Returns the grown boxes (the others unchanged).
    """
    import open3d as o3d

    if not config.complete_by_motion:
        cost = None  # which also leaves the far end alone: only the distance can contradict it
    min_points, max_probe, band = config.complete_min_points, config.complete_max_probe, config.complete_band

    out = boxes.copy()
    if not kept.any() or len(points) == 0:
        return out
    p64 = points.astype(np.float64)
    for k in np.flatnonzero(kept):
        b = boxes[k]
        radius = 0.5 * float(np.hypot(b[3], b[4])) + config.complete_reach
        zlo, zhi = b[2] - b[5] / 2 - 0.5, b[2] + b[5] / 2 + 0.5
        near = np.flatnonzero((np.hypot(p64[:, 0] - b[0], p64[:, 1] - b[1]) < radius)
                              & (p64[:, 2] > zlo) & (p64[:, 2] < zhi))
        if len(near) < min_points:
            continue
        region = p64[near]
        inside = points_in_boxes(region, b[None], margin=config.complete_margin) == 0
        if not inside.any():
            continue
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(region))
        lab = np.asarray(pcd.cluster_dbscan(eps=config.complete_eps, min_points=min_points), dtype=np.int64)
        take = inside.copy()
        ids = np.unique(lab[inside & (lab >= 0)])
        for sid in ids.tolist():
            piece = lab == sid
            if (piece & inside).sum() >= config.complete_share * piece.sum():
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
                as_box = float(cost(apply_transform(box_T[k], q)).mean())
                as_ego = float(cost(apply_transform(ego_T, q)).mean())
                if as_ego - as_box >= config.complete_min_gain:
                    take |= lab == sid
        moving = headings is not None and np.isfinite(headings[k])
        yaw = float(headings[k]) if moving else b[6]
        c, s_ = np.cos(yaw), np.sin(yaw)
        q_all = points_to_box_frame(region, np.r_[b[:6], yaw])  # (R, 3), x along yaw
        q = q_all[take]
        lo, hi = q.min(0), q.max(0)
        if (moving and config.complete_length > 0 and hi[0] - lo[0] < config.complete_length and cost is not None
                and box_T is not None and ego_T is not None):
            # The sides and roof beyond the far end (see the docstring).
            away = float(np.dot([c, s_], b[:2] - np.asarray(sensor_xy)))
            zone = ((q_all[:, 1] > lo[1] - band) & (q_all[:, 1] < hi[1] + band)
                    & (q_all[:, 2] > lo[2] - band) & (q_all[:, 2] < hi[2] + band) & ~take)
            if away >= 0:
                zone &= (q_all[:, 0] > hi[0]) & (q_all[:, 0] <= lo[0] + config.complete_length)
            else:
                zone &= (q_all[:, 0] < lo[0]) & (q_all[:, 0] >= hi[0] - config.complete_length)
            rows = np.flatnonzero(zone)
            if len(rows) >= min_points:
                faces = rows[_faces_across(region, rows, np.array([c, s_, 0.0]))]
                ok = True
                if len(faces) >= max(min_points, config.complete_face_share * len(rows)):
                    if len(faces) > max_probe:
                        faces = np.random.default_rng(1).choice(faces, max_probe, replace=False)
                    qq = region[faces]
                    as_box = float(cost(apply_transform(box_T[k], qq)).mean())
                    as_ego = float(cost(apply_transform(ego_T, qq)).mean())
                    ok = as_box <= as_ego + config.complete_extend_tolerance
                if ok:
                    take[rows] = True
                    q = q_all[take]
                    lo, hi = q.min(0), q.max(0)
        size = hi - lo
        if np.any(size > np.asarray(config.max_size)):
            continue
        mid = 0.5 * (lo + hi)
        out[k, :3] = b[:3] + np.array([c * mid[0] - s_ * mid[1], s_ * mid[0] + c * mid[1], mid[2]])
        out[k, 3:6] = np.maximum(size, 0.3)
        out[k, 6] = (yaw + np.pi) % (2 * np.pi) - np.pi
    return out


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
            fit = cost(apply_row_transforms(box_T[kidx[pb]], points[rows[pp]]))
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


def lowest_rows(points: np.ndarray, free: np.ndarray, ground: np.ndarray, boxes: np.ndarray, *,
                margin: float, reach: float) -> np.ndarray:
    """Index of the box whose lowest rows each row is, ``(N,)`` int64 in [-1, K) (-1: none).

    A box fitted to an object's rows above a height cut (the movers pass takes rows at least
    ``min_height`` above the local ground) leaves out its lowest part: tyres, bumpers and feet,
    some of which the ground fit took and some it did not. Both kinds join the box when they lie
    within ``reach`` (m) below its bottom, inside its footprint grown by ``margin``; ground rows
    also join inside the box itself (the :func:`assign_points` rule).

    points: (N,3) sensor frame. free: (N,) bool the rows that may join (finite, no box's yet).
    ground: (N,) bool the ground fit's rows. boxes: (K,7) source frame.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    everyone = np.ones(len(boxes), bool)
    out = assign_points(points, free & ground, ground, boxes, everyone, margin=margin, ground_reach=reach)
    under = boxes.copy()
    under[:, 2] -= (boxes[:, 5] + reach) / 2
    under[:, 5] = reach
    feet = assign_points(points, free & ~ground, ground, under, everyone, margin=margin)
    return np.where(out >= 0, out, feet)
