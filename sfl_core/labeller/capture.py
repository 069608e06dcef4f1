"""Moving boxes refitted with each row's capture time: the smear of fast objects undone.

A spinning lidar takes a sweep over tens of milliseconds and records each return where the
object was at that instant; a sweep is compensated for the ego motion, not for the objects'.
Argoverse 2 carries two lidars whose spins are about 50 ms apart, so every object is seen twice
per sweep, once by each, and a car at 10 m/s shows two copies half a metre apart. Registering
such a car as one rigid body matches the copies across the lidars and biases its motion by tens
of centimetres (measured on the Argoverse 2 pair: 0.1 m on a car passing at 8 m/s).

With each row's time ``o`` (seconds after its sweep's timestamp) and a box's motion ``D`` over
the interval ``dt`` between the sweeps, a row seen at ``p`` was at ``p - D(p) * o / dt`` at its
sweep's timestamp, if the object keeps its velocity within a sweep. The refit is robust
point-to-plane Gauss-Newton over ``[yaw, tx, ty]`` from the labeller's motion
(:func:`timed_planar_icp`): every step undoes the smear of the box's rows and of the target rows
around it under the motion being fitted, so it minimises one objective (undoing the smear with a
motion, then registering, then undoing again drifts: measured, the Argoverse 2 car's yaw moved
0.05 rad over four such rounds). The motion is the box's motion between the timestamps, which is
what its flow is: each row of the source moves by it from where it was seen, as in a
box-derived ground truth.

The refit is kept when it fits the target better (the mean truncated distance, each side undone
under its own motion) and when it changes the motion by no more than the smear can explain: the
object's speed times its rows' spread of capture times, plus ``slack``.
"""

from __future__ import annotations

import numpy as np

from ..frames import apply_transform
from ..ops.planar_icp import apply_planar_motion, planar_step
from ..preprocess.normals import estimate_normals
from .config import CaptureConfig

__all__ = ["capture_times", "refit_with_capture_time", "smear_cost", "undo_smear"]


def capture_times(pair) -> tuple[np.ndarray, np.ndarray, float] | None:
    """``(time1 (N,), time2 (M,), dt)`` of a :class:`~sfl_core.types.ScanPair`: each row's capture
    time in both scans and the seconds between the sweeps' timestamps; None unless both scans
    record per-point times and the timestamps increase."""
    ts = pair.timestamps
    if pair.time1 is None or pair.time2 is None or ts is None or not ts[1] > ts[0]:
        return None
    return pair.time1, pair.time2, float(ts[1] - ts[0])


def undo_smear(points: np.ndarray, time: np.ndarray, dt: float, centre: np.ndarray, motion: np.ndarray,
               *, target: bool = False) -> np.ndarray:
    """Where each row was at its sweep's timestamp, ``(P,3)`` float64.

    points: (P,3) float, target frame (the source rows ego-moved). time: (P,) seconds after the
    sweep's timestamp. dt: seconds between the two sweeps. centre, motion: the box's planar
    motion ``[yaw, tx, ty]`` over ``dt`` about ``centre`` (3,), target frame. target: the rows are
    the target's, which the motion reached: their velocity is that of the source point the
    motion maps onto them.
    """
    pts = np.asarray(points, dtype=np.float64)
    if target:  # the motion's inverse: back by the shift, then the opposite turn about the centre
        start = apply_planar_motion(pts - np.array([motion[1], motion[2], 0.0]), centre, np.array([-motion[0], 0.0, 0.0]))
        shift = pts - start
    else:
        shift = apply_planar_motion(pts, centre, motion) - pts
    return pts - shift * (np.asarray(time, dtype=np.float64)[:, None] / dt)


def _cost(src, t1, tgt, t2, dt, centre, motion, tau) -> float:
    """Mean distance (truncated at ``tau``) of the source rows, smear undone and moved, to the
    target rows, smear undone, both under ``motion``."""
    from scipy.spatial import cKDTree

    moved = apply_planar_motion(undo_smear(src, t1, dt, centre, motion), centre, motion)
    d, _ = cKDTree(undo_smear(tgt, t2, dt, centre, motion, target=True)).query(moved, distance_upper_bound=tau)
    return float(np.minimum(d, tau).mean())


def smear_cost(points1, time1, points2, time2, ego_T, dt, box, rows, motion, *, tau: float = 0.2) -> float:
    """How well box ``box (7,)`` with rows ``points1[rows]`` fits ``points2`` under ``motion
    [yaw, tx, ty]`` (about its ego-moved centre) with both sides' smear undone: the mean distance
    in metres, truncated at ``tau`` (the refit's acceptance test; arguments as in
    :func:`refit_with_capture_time`)."""
    c = apply_transform(ego_T, np.asarray(box, dtype=np.float64)[None, :3], dtype=np.float64)[0]
    src = apply_transform(ego_T, points1[rows], dtype=np.float64)
    return _cost(src, np.asarray(time1, dtype=np.float64)[rows], np.asarray(points2, dtype=np.float64),
                 np.asarray(time2, dtype=np.float64), dt, c, np.asarray(motion, dtype=np.float64), tau)


def timed_planar_icp(src, t1, tgt, t2, dt, *, centre, init, distances, iterations, fit_yaw, sensor,
                     tol: float = 1e-5) -> np.ndarray:
    """Robust point-to-plane ICP over ``[yaw, tx, ty]`` with each side's smear undone under the
    motion being fitted, ``(3,)`` float64.

    src: (P,3) source rows, ego-moved (target frame); t1: (P,) their capture times. tgt: (Q,3)
    target rows; t2: (Q,) theirs (s after each sweep's timestamp). dt: seconds between the
    sweeps. Under a motion m, a correspondence (i, j) has the residual
    ``n_j . (m(undo(src_i)) - undo(tgt_j))``: a shift t moves it by ``n_j . t (1 + (t2_j - t1_i) / dt)``,
    so each correspondence's Jacobian is the plain planar ICP's scaled by that factor (exact
    for the shift, to first order for the yaw). The target is undone again at every step; its
    normals are estimated once per stage.
    """
    from scipy.spatial import cKDTree

    c = np.asarray(centre, dtype=np.float64)
    m = np.asarray(init, dtype=np.float64).copy()
    for dist in distances:
        k = dist / 2.0
        tt = undo_smear(tgt, t2, dt, c, m, target=True)
        normals = estimate_normals(tt.astype(np.float32), knn=12, sensor_origin=sensor).astype(np.float64)
        for _ in range(iterations):
            tt = undo_smear(tgt, t2, dt, c, m, target=True)
            y = apply_planar_motion(undo_smear(src, t1, dt, c, m), c, m)
            _, idx = cKDTree(tt).query(y, distance_upper_bound=dist)
            ok = idx < len(tt)
            if ok.sum() < 3:
                break
            j = idx[ok]
            step = planar_step(y[ok], tt[j], normals[j], c, m, k, fit_yaw=fit_yaw,
                               scale=1.0 + (t2[j] - t1[ok]) / dt)
            m += step
            if np.abs(step).max() < tol:
                break
    return m


def refit_with_capture_time(
    points1: np.ndarray,
    time1: np.ndarray,
    points2: np.ndarray,
    time2: np.ndarray,
    ego_T: np.ndarray,
    dt: float,
    boxes: np.ndarray,
    rows: tuple[np.ndarray, ...],
    motion: np.ndarray,
    config: CaptureConfig,
    *,
    sensor: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Refit each box's planar motion with the rows' capture times (module docstring).

    points1: (N,3) the source rows, sensor frame, z up; time1: (N,) their capture times (s after
    the source sweep's timestamp). points2: (M,3) the target rows that may match (finite,
    non-ground), target frame; time2: (M,) theirs. ego_T: (4,4) source -> target. dt: seconds
    between the sweeps' timestamps. boxes: (K,7) source frame; rows: K arrays of the rows of
    ``points1`` each box moves; motion: (K,3) each box's ``[yaw, tx, ty]`` relative to the ego
    motion, about its ego-moved centre (the labeller's box motion). sensor: the lidar's position.

    Returns ``(motion (K,3) float64, refitted (K,) bool)``: the new motions, equal to the given
    ones where not refitted (too slow, too few rows, or a refit that fits worse or changes more
    than the smear explains).
    """
    from scipy.spatial import cKDTree

    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    motion = np.asarray(motion, dtype=np.float64).reshape(-1, 3)
    if len(rows) != len(boxes) or len(motion) != len(boxes):
        raise ValueError(f"boxes ({len(boxes)}), rows ({len(rows)}) and motion ({len(motion)}) must match")
    if not dt > 0:
        raise ValueError(f"dt must be positive seconds between the sweeps, got {dt}")
    if np.shape(time1) != (len(points1),) or np.shape(time2) != (len(points2),):
        raise ValueError("time1 and time2 must give one time per row of points1 and points2")
    out, refitted = motion.copy(), np.zeros(len(boxes), bool)
    if not config.enabled or len(points2) < config.min_rows or not len(boxes):
        return out, refitted
    tgt_all = np.asarray(points2, dtype=np.float64)
    time1, time2 = np.asarray(time1, dtype=np.float64), np.asarray(time2, dtype=np.float64)
    tree = cKDTree(tgt_all[:, :2])
    centres = apply_transform(ego_T, boxes[:, :3], dtype=np.float64)
    for k, (box, r, m0) in enumerate(zip(boxes, rows, motion)):
        step = float(np.hypot(m0[1], m0[2]))
        if len(r) < config.min_rows or step < config.min_motion:
            continue
        c = centres[k]
        near = np.asarray(tree.query_ball_point(c[:2] + m0[1:], 0.5 * np.hypot(box[3], box[4]) + config.reach),
                          dtype=np.int64)
        if len(near) < config.min_rows:
            continue
        if len(r) > config.max_rows:
            r = r[np.linspace(0, len(r) - 1, config.max_rows).astype(np.int64)]
        src = apply_transform(ego_T, points1[r], dtype=np.float64)
        t1, tgt, t2 = time1[r], tgt_all[near], time2[near]
        times = np.concatenate([t1, t2])
        spread = float(np.percentile(times, 95) - np.percentile(times, 5))
        bound = step / dt * spread + config.slack
        m = timed_planar_icp(src, t1, tgt, t2, dt, centre=c, init=m0, distances=config.distances,
                             iterations=config.iterations, fit_yaw=box[3] > config.yaw_length, sensor=sensor)
        change = float(np.hypot(m[1] - m0[1], m[2] - m0[2]) + abs(m[0] - m0[0]) * 0.5 * box[3])
        if change > bound:
            continue
        if _cost(src, t1, tgt, t2, dt, c, m, config.tau) < _cost(src, t1, tgt, t2, dt, c, m0, config.tau):
            out[k], refitted[k] = m, True
    return out, refitted
