"""From the kept boxes to a rigid flow for every row of the source scan (notes section 5).

:func:`box_transforms` composes each box's transform (ego, then the box's own motion about its
ego-moved centre; :func:`box_motion` reads that motion back); after the ego polish, :func:`ground_rises` or :func:`vertical_offsets` give
the kept boxes the rise relative to the ego motion that a yaw and an x-y shift cannot express
(``KeepConfig.vertical``); :func:`rigid_flow` moves every row by its box's transform or by the
ego motion. Which boxes are kept and which rows they take is :mod:`sfl_core.labeller.keep`.

Every non-ground finite row inside a kept box moves by that box's composed transform; every
other row (ground, points outside the crop or the sample, non-kept boxes) moves by the ego
motion. Rows with non-finite coordinates get NaN flow. Because every motion is rigid the flow is
defined for all rows, not only the sample.
"""

from __future__ import annotations

import numpy as np

from ..frames import apply_row_transforms, apply_transform
from ..ops.boxes import points_in_boxes
from ..ops.robust import tukey_weights
from ..ops.so3 import make_transform, yaw_rotation


def box_transforms(ego_T: np.ndarray, boxes: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """Composed per-box transforms ``(K,4,4)``: ego, then yaw ``motion[:,0]`` about the ego-moved
    centre and x-y translation ``motion[:,1:3]``.

    ego_T: (4,4) source -> target. boxes: (K,7) source frame. motion: (K,3) [yaw, tx, ty].
    """
    K = len(boxes)
    c_e = apply_transform(ego_T, boxes[:, :3], dtype=np.float64)  # (K, 3)
    Rz = yaw_rotation(motion[:, 0]) if K else np.zeros((0, 3, 3))
    shift = np.column_stack([motion[:, 1:3], np.zeros(K)]) if K else np.zeros((0, 3))
    t = c_e - np.einsum("kij,kj->ki", Rz, c_e) + shift
    local = make_transform(Rz, t) if K else np.zeros((0, 4, 4))
    return local @ ego_T if K else local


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
        moved = apply_transform(box_T[k], points[rows], dtype=np.float64)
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
                w = tukey_weights(r, kw)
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


def box_motion(ego_T: np.ndarray, box: np.ndarray, box_T: np.ndarray) -> np.ndarray:
    """The planar motion ``[yaw, tx, ty]`` (relative to the ego motion, about the box's ego-moved
    centre) of the box transform ``box_T (4,4)``: the inverse of
    :func:`box_transforms` for one box ``box (7,)``."""
    local = np.asarray(box_T, dtype=np.float64) @ np.linalg.inv(np.asarray(ego_T, dtype=np.float64))
    yaw = float(np.arctan2(local[1, 0], local[0, 0]))
    c_e = (np.asarray(ego_T, dtype=np.float64) @ np.append(box[:3], 1.0))[:3]
    shift = local[:3, 3] - c_e + local[:3, :3] @ c_e
    return np.array([yaw, shift[0], shift[1]])


def rigid_flow(points: np.ndarray, valid: np.ndarray, ego_T: np.ndarray, box_T: np.ndarray,
               point_box: np.ndarray) -> np.ndarray:
    """Flow (N,3) float32 for every row: ``T @ p - p`` with T the row's box transform or ``ego_T``.

    Non-finite rows get NaN. Computed in float64.
    """
    p = points.astype(np.float64)
    out = np.full(p.shape, np.nan)
    v = valid & (point_box < 0)
    out[v] = apply_transform(ego_T, p[v]) - p[v]
    moved = valid & (point_box >= 0)
    if moved.any():
        pm = p[moved]
        out[moved] = apply_row_transforms(box_T[point_box[moved]], pm) - pm
    return out.astype(np.float32)
