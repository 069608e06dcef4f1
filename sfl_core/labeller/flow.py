"""From optimised boxes to a rigid flow for every row of the source scan (notes section 5).

A box is kept when its motion probability exceeds ``keep_threshold``, it holds at least
``min_points`` source points, and it survives a bird's-eye-view overlap filter after being
tightened to its points. Every non-ground finite row inside a kept box moves by that box's composed
transform (ego, then the box's motion about its centre); every other row (ground, points outside
the crop or the sample, non-kept boxes) moves by the ego motion. Rows with non-finite coordinates
get NaN flow. Because every motion is rigid the flow is defined for all rows, not only the sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ops.boxes import bev_nms, points_in_boxes, tighten_boxes
from ..ops.so3 import make_transform, yaw_rotation


@dataclass(frozen=True)
class KeepConfig:
    """Which optimised boxes move their points."""

    keep_threshold: float = 0.85
    """Minimum motion probability P_M of a kept box."""
    min_points: int = 50
    """Minimum number of (full-resolution, non-ground) source points in a kept box (nuScenes: 20)."""
    nms_iou: float = 0.15
    """Bird's-eye-view IoU above which the less probable of two kept boxes is dropped."""
    assign_margin: float = 0.1
    """Kept boxes are grown by this (m) when assigning points, after tightening."""
    min_size: float = 0.3
    """Tightened boxes keep at least this extent (m) on each axis."""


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


def select_boxes(
    points: np.ndarray, boxes: np.ndarray, motion_prob: np.ndarray, config: KeepConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decide which boxes are kept; return ``(kept (K,) bool, tightened boxes (K,7), counts (K,))``.

    points: (N,3) finite non-ground source points at full resolution, source frame.
    Counts are the points inside each (untightened) box; tightening uses the points each box
    holds when points go to the nearest box centre.
    """
    K = len(boxes)
    if K == 0:
        return np.zeros(0, bool), boxes.copy(), np.zeros(0, np.int64)
    pb = points_in_boxes(points.astype(np.float64), boxes)
    counts = np.bincount(pb[pb >= 0], minlength=K)
    cand = (motion_prob > config.keep_threshold) & (counts >= config.min_points)
    tight = tighten_boxes(points.astype(np.float64), pb, boxes, min_size=config.min_size)
    kept = np.zeros(K, bool)
    idx = np.flatnonzero(cand)
    if len(idx):
        keep = bev_nms(tight[idx], motion_prob[idx], config.nms_iou)
        kept[idx[keep]] = True
    return kept, tight, counts


def assign_points(
    points: np.ndarray, valid: np.ndarray, ground: np.ndarray, boxes: np.ndarray, kept: np.ndarray,
    *, margin: float,
) -> np.ndarray:
    """Kept box index for every row (-1 = ego only). points (N,3), valid/ground (N,) bool."""
    out = np.full(len(points), -1, dtype=np.int64)
    kidx = np.flatnonzero(kept)
    rows = np.flatnonzero(valid & ~ground)
    if len(kidx) == 0 or len(rows) == 0:
        return out
    local = points_in_boxes(points[rows].astype(np.float64), boxes[kidx], margin=margin)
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
