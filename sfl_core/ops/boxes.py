"""Oriented 3D boxes: layout, corners, which points are inside, bird's-eye-view overlap.

Box layout, one row per box, ``(K, 7)`` float: ``[cx, cy, cz, l, w, h, yaw]``

- ``cx, cy, cz``: the box CENTRE in the sensor frame (x forward, y left, z up), metres. ``cz`` is
  the height of the centre, so the box spans ``cz - h/2 .. cz + h/2``.
- ``l, w, h``: full extents along the box's own x axis (the heading), y axis (left of the heading)
  and z axis (up), metres, ``>= 0``.
- ``yaw``: the heading, radians, counter-clockwise about +z from +x; yaw 0 puts ``l`` along +x.
  ``yaw`` and ``yaw + pi`` give the same footprint.

Box frame of box ``b``: ``q = yaw_to_matrix(yaw)^T @ (p - [cx, cy, cz])``; a point is inside when
``|q| <= [l, w, h] / 2`` on every axis (the boundary counts as inside)::

    sensor frame, top view (z out of the page)      box frame, top view           side view

        y (left)                                          x_box (heading)                 z
        ^     x_box                                        ^                              ^
        |    /                                    1 +------|------+ 0       4..7 +-------+ cz + h/2
        |   /   yaw: from +x to x_box,              |      |      |              |   c   |
        |  /    counter-clockwise about +z    y_box <------c      |  l      0..3 +-------+ cz - h/2
        | / )                                       |             |
        +-----------> x (forward)                 2 +-------------+ 3
                                                           w

Corner order (:func:`box_corners`): 0 front-right ``(+l/2, -w/2)``, 1 front-left ``(+l/2, +w/2)``,
2 rear-left ``(-l/2, +w/2)``, 3 rear-right ``(-l/2, -w/2)`` on the bottom face ``z = -h/2``, which
is counter-clockwise seen from above; 4-7 are the same four on the top face ``z = +h/2``.

Point arrays are ``(N,3)`` in the same frame as the boxes. Rows with non-finite coordinates are
treated as outside every box, so outputs line up row by row with the input.
"""

from __future__ import annotations

import itertools

import numpy as np

from .so3 import yaw_rotation

__all__ = [
    "PointTree",
    "yaw_to_matrix",
    "box_corners",
    "boxes_to_corners",
    "points_to_box_frame",
    "boxes_to_local",
    "box_point_pairs",
    "points_in_boxes",
    "points_in_boxes_mask",
    "bev_corners",
    "bev_iou",
    "bev_nms",
    "tighten_boxes",
]

# Corner signs in box-frame units of (l/2, w/2, h/2), in the documented order.
_CORNER_SIGNS = np.array(
    [[1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
     [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1]],
    dtype=np.float64,
)
# Boxes per KD-tree call in box_point_pairs, bounding the memory of the candidate lists.
_BOX_CHUNK = 64
# Box pairs per batch in bev_iou, bounding the (P, 24, 2) work arrays to a few tens of MB.
_PAIR_CHUNK = 32768


def _check_boxes(name: str, boxes) -> np.ndarray:
    arr = np.asarray(boxes)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{name} must have shape (K, 7) = [cx, cy, cz, l, w, h, yaw], got {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    if np.any(arr[:, 3:6] < 0):
        raise ValueError(f"{name} has negative sizes (columns l, w, h must be >= 0)")
    return arr


def _check_points(name: str, points) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


class PointTree:
    """A point cloud with a KD-tree over its finite rows, built once.

    Every box query (:func:`points_in_boxes`, :func:`points_in_boxes_mask`,
    :func:`box_point_pairs`) builds such a tree over its points; pass a ``PointTree`` in place
    of the points to share one tree between several queries on the same cloud.

    points: (N, 3) float, sensor frame (converted to float64; keep ``.points`` for other uses).
    """

    def __init__(self, points: np.ndarray) -> None:
        from scipy.spatial import cKDTree  # imported here: scipy.spatial takes 0.25 s to import

        self.points = _check_points("points", points)
        self.finite_rows = np.flatnonzero(np.isfinite(self.points).all(axis=1))
        self.tree = cKDTree(self.points[self.finite_rows]) if self.finite_rows.size else None

    def __len__(self) -> int:
        return len(self.points)


def _as_tree(points) -> PointTree:
    return points if isinstance(points, PointTree) else PointTree(points)


def _check_margin(margin) -> float:
    m = float(margin)
    if not np.isfinite(m):
        raise ValueError(f"margin must be a finite number of metres, got {margin!r}")
    return m


def yaw_to_matrix(yaw) -> np.ndarray:
    """Rotation matrix of a box heading: box frame -> sensor frame.

    yaw: float or (...,) float, radians, counter-clockwise about +z. Returns (..., 3, 3) float64.
    """
    return yaw_rotation(yaw)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """The eight corners of each box, in the order drawn at the top of this module.

    boxes: (K, 7) float. Returns (K, 8, 3) float64, sensor frame.
    """
    bx = _check_boxes("boxes", boxes)
    local = 0.5 * bx[:, None, 3:6] * _CORNER_SIGNS[None]  # (K, 8, 3)
    R = yaw_to_matrix(bx[:, 6])  # (K, 3, 3)
    return np.einsum("kij,kcj->kci", R, local) + bx[:, None, :3]


boxes_to_corners = box_corners


def points_to_box_frame(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Coordinates of points in one box's frame (origin at the centre, x along the heading).

    points: (N, 3) float, sensor frame. box: (7,) float. Returns (N, 3) float64.
    """
    b = np.asarray(box)
    if b.shape != (7,):
        raise ValueError(f"box must be a single box of shape (7,), got {b.shape}")
    return boxes_to_local(points, b[None])[0]


def grown_box(box: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The smallest box with ``box``'s heading that holds both ``box`` and ``points``.

    box: (7,) float [x, y, z, l, w, h, yaw], sensor frame. points: (N, 3) float, same frame.
    Returns (7,) float64; ``box`` itself (as float64) when ``points`` is empty.
    """
    b = np.asarray(box, dtype=np.float64)
    local = points_to_box_frame(points, b)
    if len(local) == 0:
        return b.copy()
    half = b[3:6] / 2
    lo, hi = np.minimum(-half, local.min(axis=0)), np.maximum(half, local.max(axis=0))
    mid = (lo + hi) / 2
    c, s = np.cos(b[6]), np.sin(b[6])
    centre = b[:3] + np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1], mid[2]])
    return np.array([*centre, *(hi - lo), b[6]])


def boxes_to_local(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Coordinates of every point in every box's frame; dense, so for small ``K * N`` only.

    points: (N, 3) float, sensor frame. boxes: (K, 7) float. Returns (K, N, 3) float64.
    """
    pts = _check_points("points", points)
    bx = _check_boxes("boxes", boxes)
    d = pts[None, :, :] - bx[:, None, :3]  # (K, N, 3)
    c, s = np.cos(bx[:, 6])[:, None], np.sin(bx[:, 6])[:, None]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)


def _pairs(
    cloud: PointTree, bx: np.ndarray, margin: float, workers: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(box, point) pairs with the point inside the box grown by ``margin``, and their squared
    centre distances, sorted by box then point."""
    empty = np.zeros(0, dtype=np.int64)
    finite_rows = cloud.finite_rows
    half = 0.5 * bx[:, 3:6] + margin  # (K, 3)
    usable = np.flatnonzero(np.all(half >= 0, axis=1))
    if finite_rows.size == 0 or usable.size == 0:
        return empty, empty, np.zeros(0)
    fpts = cloud.points[finite_rows]
    tree = cloud.tree
    # The slack keeps points exactly on a corner, which the tree may exclude by rounding.
    radius = np.linalg.norm(half, axis=1) * (1 + 1e-9) + 1e-9
    out_b, out_p, out_d = [], [], []
    for start in range(0, usable.size, _BOX_CHUNK):
        kb = usable[start:start + _BOX_CHUNK]
        lists = tree.query_ball_point(bx[kb, :3], r=radius[kb], workers=workers, return_sorted=False)
        counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=kb.size)
        cand = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(counts.sum()))
        box_of = np.repeat(kb, counts)
        d = fpts[cand] - bx[box_of, :3]  # (C, 3)
        c, s = np.cos(bx[box_of, 6]), np.sin(bx[box_of, 6])
        qx = c * d[:, 0] + s * d[:, 1]
        qy = -s * d[:, 0] + c * d[:, 1]
        h = half[box_of]
        inside = (np.abs(qx) <= h[:, 0]) & (np.abs(qy) <= h[:, 1]) & (np.abs(d[:, 2]) <= h[:, 2])
        out_b.append(box_of[inside])
        out_p.append(finite_rows[cand[inside]])
        out_d.append(np.einsum("ij,ij->i", d[inside], d[inside]))
    b, p, d2 = np.concatenate(out_b), np.concatenate(out_p), np.concatenate(out_d)
    order = np.lexsort((p, b))
    return b[order], p[order], d2[order]


def box_point_pairs(
    points: np.ndarray, boxes: np.ndarray, *, margin: float = 0.0, workers: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Every (box, point) pair with the point inside the box, sparse.

    Each box is grown by ``margin`` metres on every side (negative shrinks; a box shrunk past
    zero holds nothing). A KD-tree over the points is queried once per box with the box's
    circumscribed radius, then the candidates are tested exactly in the box frame, so the cost
    is about the number of candidate pairs, not ``N * K``.

    points: (N, 3) float, sensor frame, or a :class:`PointTree` over them. boxes: (K, 7) float.
    workers: threads for scipy.
    Returns ``(box_idx (P,), point_idx (P,))`` int64, sorted by box then point.
    """
    cloud = _as_tree(points)
    bx = _check_boxes("boxes", boxes)
    b, p, _ = _pairs(cloud, bx, _check_margin(margin), workers)
    return b, p


def points_in_boxes(
    points: np.ndarray, boxes: np.ndarray, *, margin: float = 0.0, workers: int = 1
) -> np.ndarray:
    """Index of the box containing each point, -1 for none.

    A point inside several boxes gets the one whose centre is nearest (3D Euclidean distance;
    ties go to the lower box index). ``margin`` grows every box as in :func:`box_point_pairs`.

    points: (N, 3) float, sensor frame, or a :class:`PointTree` over them. boxes: (K, 7) float.
    Returns (N,) int64 in [-1, K).
    """
    cloud = _as_tree(points)
    bx = _check_boxes("boxes", boxes)
    out = np.full(len(cloud), -1, dtype=np.int64)
    b, p, d2 = _pairs(cloud, bx, _check_margin(margin), workers)
    if p.size:
        order = np.lexsort((b, d2, p))
        p, b = p[order], b[order]
        first = np.ones(p.size, dtype=bool)
        first[1:] = p[1:] != p[:-1]
        out[p[first]] = b[first]
    return out


def points_in_boxes_mask(
    points: np.ndarray, boxes: np.ndarray, *, margin: float = 0.0, workers: int = 1
) -> np.ndarray:
    """Dense membership: ``mask[i, k]`` is True when point i is inside box k (grown by ``margin``).

    points: (N, 3) float, or a :class:`PointTree` over them. boxes: (K, 7) float.
    Returns (N, K) bool; mind the memory for large K.
    """
    cloud = _as_tree(points)
    bx = _check_boxes("boxes", boxes)
    mask = np.zeros((len(cloud), bx.shape[0]), dtype=bool)
    b, p, _ = _pairs(cloud, bx, _check_margin(margin), workers)
    mask[p, b] = True
    return mask


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """Bird's-eye-view footprint of each box: corners 0-3, counter-clockwise seen from above.

    boxes: (K, 7) float. Returns (K, 4, 2) float64, sensor-frame x, y.
    """
    bx = _check_boxes("boxes", boxes)
    return _bev_corners(bx)


def _bev_corners(bx: np.ndarray) -> np.ndarray:
    local = 0.5 * bx[:, None, 3:5] * _CORNER_SIGNS[None, :4, :2]  # (K, 4, 2)
    c, s = np.cos(bx[:, 6])[:, None], np.sin(bx[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], axis=-1) + bx[:, None, :2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _quad_intersection_area(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Area of the intersection of convex quadrilaterals, pair by pair.

    A, B: (P, 4, 2) float64, counter-clockwise. The intersection polygon's vertices are among the
    corners of each inside the other and the edge-edge crossings (4 + 4 + 16 candidates); they
    are ordered by angle about their centroid and measured with the shoelace formula.
    """
    P = A.shape[0]
    eA = np.roll(A, -1, axis=1) - A  # (P, 4, 2), edge k runs from corner k to corner k+1
    eB = np.roll(B, -1, axis=1) - B
    lenA = np.linalg.norm(eA, axis=-1)  # (P, 4)
    lenB = np.linalg.norm(eB, axis=-1)
    scale = np.maximum(lenA.max(axis=1), lenB.max(axis=1))  # (P,)
    tol = 1e-9 * (1.0 + scale)

    # Signed distance of each corner to each edge line of the other box (>= 0 is the inner side).
    dA = _cross(eB[:, None], A[:, :, None] - B[:, None]) / np.maximum(lenB, 1e-300)[:, None]  # (P, 4, 4)
    a_in_b = np.all(dA >= -tol[:, None, None], axis=2)  # (P, 4)
    dB = _cross(eA[:, None], B[:, :, None] - A[:, None]) / np.maximum(lenA, 1e-300)[:, None]
    b_in_a = np.all(dB >= -tol[:, None, None], axis=2)

    # Crossing of edge k of A with edge m of B: A[k] + t eA[k] = B[m] + u eB[m].
    da, db = eA[:, :, None], eB[:, None]  # (P, 4, 1, 2), (P, 1, 4, 2)
    w = B[:, None] - A[:, :, None]  # (P, 4, 4, 2)
    den = _cross(da, db)  # (P, 4, 4)
    ok = np.abs(den) > 1e-12 * lenA[:, :, None] * lenB[:, None, :]
    den = np.where(ok, den, 1.0)
    t = _cross(w, db) / den
    u = _cross(w, da) / den
    eps = 1e-9
    ok &= (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    crossings = A[:, :, None] + t[..., None] * da  # (P, 4, 4, 2)

    pts = np.concatenate([A, B, crossings.reshape(P, 16, 2)], axis=1)  # (P, 24, 2)
    valid = np.concatenate([a_in_b, b_in_a, ok.reshape(P, 16)], axis=1)  # (P, 24)
    count = valid.sum(axis=1)
    centroid = (pts * valid[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = pts - centroid[:, None]
    ang = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(ang, axis=1)
    rel = np.take_along_axis(rel, order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    # Padding slots repeat the first vertex, so they add zero-length edges to the ring.
    rel = np.where(valid[..., None], rel, rel[:, :1])
    area = 0.5 * _cross(rel, np.roll(rel, -1, axis=1)).sum(axis=1)
    return np.where(count >= 3, np.maximum(area, 0.0), 0.0)


def bev_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Rotated-rectangle intersection over union of every pair of footprints in the x-y plane.

    Heights are ignored. Pairs whose centres are farther apart than the sum of their
    half-diagonals get 0 without further work; the rest are clipped in vectorised batches.
    Degenerate footprints (zero area) have IoU 0 with everything.

    boxes_a: (K, 7) float. boxes_b: (L, 7) float. Returns (K, L) float64 in [0, 1].
    """
    a = _check_boxes("boxes_a", boxes_a)
    b = _check_boxes("boxes_b", boxes_b)
    iou = np.zeros((a.shape[0], b.shape[0]), dtype=np.float64)
    if iou.size == 0:
        return iou
    area_a = a[:, 3] * a[:, 4]
    area_b = b[:, 3] * b[:, 4]
    rad_a = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rad_b = 0.5 * np.hypot(b[:, 3], b[:, 4])
    gap = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])  # (K, L)
    near = (gap <= rad_a[:, None] + rad_b[None, :]) & (area_a[:, None] > 0) & (area_b[None, :] > 0)
    ia, ib = np.nonzero(near)
    if ia.size == 0:
        return iou
    ca, cb = _bev_corners(a), _bev_corners(b)
    for start in range(0, ia.size, _PAIR_CHUNK):
        i, j = ia[start:start + _PAIR_CHUNK], ib[start:start + _PAIR_CHUNK]
        origin = a[i, None, :2]  # work relative to box a's centre, for precision far from the sensor
        inter = _quad_intersection_area(ca[i] - origin, cb[j] - origin)
        inter = np.minimum(inter, np.minimum(area_a[i], area_b[j]))
        union = area_a[i] + area_b[j] - inter
        iou[i, j] = np.clip(inter / union, 0.0, 1.0)
    return iou


def bev_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression on bird's-eye-view IoU.

    Boxes are visited by decreasing score (ties: lower index first); a box is kept unless its
    IoU with an already kept box is greater than ``iou_threshold``.

    boxes: (K, 7) float. scores: (K,) float, finite. iou_threshold: in [0, 1].
    Returns the kept indices (M,) int64, highest score first.
    """
    bx = _check_boxes("boxes", boxes)
    sc = np.asarray(scores, dtype=np.float64)
    if sc.shape != (bx.shape[0],):
        raise ValueError(f"scores must have shape ({bx.shape[0]},), one per box, got {sc.shape}")
    if not np.all(np.isfinite(sc)):
        raise ValueError("scores has non-finite entries")
    thr = float(iou_threshold)
    if not 0.0 <= thr <= 1.0:
        raise ValueError(f"iou_threshold must lie in [0, 1], got {iou_threshold!r}")
    order = np.argsort(-sc, kind="stable")
    iou = bev_iou(bx, bx)
    suppressed = np.zeros(bx.shape[0], dtype=bool)
    keep = []
    for k in order:
        if suppressed[k]:
            continue
        keep.append(k)
        suppressed |= iou[k] > thr
    return np.asarray(keep, dtype=np.int64)


def tighten_boxes(
    points: np.ndarray, point_box: np.ndarray, boxes: np.ndarray, *, min_size: float = 0.0
) -> np.ndarray:
    """Fit each box to the extent of its assigned points, in the box's own frame, keeping yaw.

    The new centre and size are the middle and extent of the assigned points along the box's
    axes, so a box shrinks around its points (and grows if points assigned to it lie outside).
    Sizes below ``min_size`` are raised to it about the same centre. Boxes with no assigned
    points are returned unchanged.

    points: (N, 3) float, sensor frame. point_box: (N,) int, box index per point, -1 = none
    (e.g. the output of :func:`points_in_boxes`). boxes: (K, 7) float.
    Returns (K, 7) float64.
    """
    pts = _check_points("points", points)
    bx = _check_boxes("boxes", boxes)
    pb = np.asarray(point_box)
    if pb.shape != (pts.shape[0],) or pb.dtype.kind not in "iu":
        raise ValueError(
            f"point_box must be an integer array of shape ({pts.shape[0]},), got {pb.dtype} {pb.shape}"
        )
    if pb.size and (pb.min() < -1 or pb.max() >= bx.shape[0]):
        raise ValueError(f"point_box values must lie in [-1, {bx.shape[0]}), -1 meaning no box")
    floor = float(min_size)
    if not (np.isfinite(floor) and floor >= 0):
        raise ValueError(f"min_size must be a non-negative number of metres, got {min_size!r}")
    out = bx.copy()
    sel = np.flatnonzero(pb >= 0)
    if sel.size == 0:
        return out
    sel = sel[np.argsort(pb[sel], kind="stable")]
    k = pb[sel].astype(np.int64)
    p = pts[sel]
    if not np.all(np.isfinite(p)):
        raise ValueError("points assigned to a box must have finite coordinates")
    d = p - bx[k, :3]
    c, s = np.cos(bx[k, 6]), np.sin(bx[k, 6])
    q = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)  # (M, 3)
    ids, start = np.unique(k, return_index=True)
    lo = np.minimum.reduceat(q, start, axis=0)
    hi = np.maximum.reduceat(q, start, axis=0)
    mid = 0.5 * (lo + hi)
    R = yaw_to_matrix(bx[ids, 6])
    out[ids, :3] = bx[ids, :3] + np.einsum("kij,kj->ki", R, mid)
    out[ids, 3:6] = np.maximum(hi - lo, floor)
    return out
