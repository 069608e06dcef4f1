"""Tests for sfl_core.ops.boxes: known answers, a plain-Python oracle, real-scan membership."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sfl_core.ops import boxes as ob


def box(cx=0.0, cy=0.0, cz=0.0, l=2.0, w=2.0, h=2.0, yaw=0.0) -> list[float]:
    return [cx, cy, cz, l, w, h, yaw]


# Plain-Python oracles, written independently of the module's vectorised code.

def naive_footprint(b) -> list[tuple[float, float]]:
    cx, cy, _, l, w, _, yaw = (float(v) for v in b)
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for u, v in ((l / 2, -w / 2), (l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2)):
        out.append((cx + c * u - s * v, cy + s * u + c * v))
    return out


def naive_clip(subject, clipper):
    """Sutherland-Hodgman: clip polygon ``subject`` by convex counter-clockwise ``clipper``."""
    out = list(subject)
    for i in range(len(clipper)):
        a, b = clipper[i], clipper[(i + 1) % len(clipper)]
        inp, out = out, []
        if not inp:
            break

        def side(p):
            return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

        def cut(p, q):
            dp = (q[0] - p[0], q[1] - p[1])
            da = (b[0] - a[0], b[1] - a[1])
            t = ((a[0] - p[0]) * da[1] - (a[1] - p[1]) * da[0]) / (dp[0] * da[1] - dp[1] * da[0])
            return (p[0] + t * dp[0], p[1] + t * dp[1])

        for j in range(len(inp)):
            cur, prev = inp[j], inp[j - 1]
            if side(cur) >= 0:
                if side(prev) < 0:
                    out.append(cut(prev, cur))
                out.append(cur)
            elif side(prev) >= 0:
                out.append(cut(prev, cur))
    return out


def naive_area(poly) -> float:
    return 0.5 * sum(poly[i - 1][0] * poly[i][1] - poly[i][0] * poly[i - 1][1] for i in range(len(poly)))


def naive_iou(a, b) -> float:
    inter = naive_area(naive_clip(naive_footprint(a), naive_footprint(b)))
    union = a[3] * a[4] + b[3] * b[4] - inter
    return inter / union if union > 0 else 0.0


def naive_points_in_boxes(points, boxes, margin=0.0) -> np.ndarray:
    out = []
    for p in points:
        best, best_d = -1, math.inf
        for k, b in enumerate(boxes):
            dx, dy, dz = p[0] - b[0], p[1] - b[1], p[2] - b[2]
            c, s = math.cos(b[6]), math.sin(b[6])
            qx, qy = c * dx + s * dy, -s * dx + c * dy
            if abs(qx) <= b[3] / 2 + margin and abs(qy) <= b[4] / 2 + margin and abs(dz) <= b[5] / 2 + margin:
                d = dx * dx + dy * dy + dz * dz
                if d < best_d:
                    best, best_d = k, d
        out.append(best)
    return np.array(out, dtype=np.int64)


def random_boxes(rng, k, spread=3.0) -> np.ndarray:
    return np.column_stack([
        rng.uniform(-spread, spread, (k, 2)), rng.uniform(-0.5, 0.5, k),
        rng.uniform(0.5, 4.0, (k, 3)), rng.uniform(-np.pi, np.pi, k),
    ])


# Corners and frames.

def test_box_corners_order_and_faces():
    c = ob.box_corners(np.array([box(1.0, 2.0, 3.0, l=4.0, w=2.0, h=1.0, yaw=0.0)]))[0]
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c[0], [3.0, 1.0, 2.5])  # front-right, bottom
    np.testing.assert_allclose(c[1], [3.0, 3.0, 2.5])  # front-left
    np.testing.assert_allclose(c[2], [-1.0, 3.0, 2.5])  # rear-left
    np.testing.assert_allclose(c[3], [-1.0, 1.0, 2.5])  # rear-right
    np.testing.assert_allclose(c[4:], c[:4] + [0.0, 0.0, 1.0])
    assert naive_area([tuple(v) for v in c[:4, :2]]) > 0  # counter-clockwise from above


def test_yaw_turns_heading_counter_clockwise():
    c = ob.box_corners(np.array([box(l=4.0, w=2.0, yaw=np.pi / 2)]))[0]
    front_mid = 0.5 * (c[0] + c[1])
    np.testing.assert_allclose(front_mid[:2], [0.0, 2.0], atol=1e-12)  # heading now +y
    np.testing.assert_allclose(ob.yaw_to_matrix(np.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(ob.boxes_to_corners(np.array([box()])), ob.box_corners(np.array([box()])))


def test_points_to_box_frame_maps_corners_to_half_sizes():
    b = np.array(box(5.0, -3.0, 1.0, l=4.0, w=2.0, h=1.5, yaw=0.7))
    q = ob.points_to_box_frame(ob.box_corners(b[None])[0], b)
    signs = np.array([[1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1]] * 2, dtype=float)
    signs[4:, 2] = 1
    np.testing.assert_allclose(q, signs * [2.0, 1.0, 0.75], atol=1e-12)
    local = ob.boxes_to_local(np.zeros((2, 3)), np.stack([b, b]))
    assert local.shape == (2, 2, 3)


# Bird's-eye-view IoU: known answers.

def test_bev_iou_known_answers():
    a = np.array([
        box(),                                       # 0 unit reference, 2 x 2
        box(cx=10.0),                                # 1 disjoint
        box(cx=1.0),                                 # 2 offset by 1 in x: IoU 1/3
        box(yaw=np.pi / 2),                          # 3 square turned 90 degrees: same footprint
        box(yaw=np.pi / 4),                          # 4 square turned 45 degrees: IoU 1/sqrt(2)
        box(yaw=np.pi),                              # 5 flipped heading: same footprint
        box(cx=2.0),                                 # 6 sharing an edge only: IoU 0
    ])
    iou = ob.bev_iou(a[:1], a)[0]
    np.testing.assert_allclose(iou, [1.0, 0.0, 1.0 / 3.0, 1.0, 1.0 / math.sqrt(2.0), 1.0, 0.0], atol=1e-12)


def test_bev_iou_rotated_rectangle_against_itself_and_turned():
    r = np.array([box(l=4.0, w=1.0, yaw=0.3), box(l=4.0, w=1.0, yaw=0.3 + np.pi / 2)])
    iou = ob.bev_iou(r, r)
    np.testing.assert_allclose(np.diag(iou), 1.0, atol=1e-12)
    # Crossed 4 x 1 rectangles share a 1 x 1 square: 1 / (4 + 4 - 1).
    np.testing.assert_allclose(iou[0, 1], 1.0 / 7.0, atol=1e-12)


def test_bev_iou_ignores_height_and_handles_far_from_origin():
    a = np.array([box(cx=1e5, cy=-2e5, cz=0.0, h=1.0, yaw=0.4)])
    b = np.array([box(cx=1e5, cy=-2e5, cz=50.0, h=3.0, yaw=0.4)])
    np.testing.assert_allclose(ob.bev_iou(a, b), [[1.0]], atol=1e-9)


def test_bev_iou_matches_clipping_oracle_on_random_boxes():
    rng = np.random.default_rng(7)
    bx = random_boxes(rng, 50)
    got = ob.bev_iou(bx, bx)
    want = np.array([[naive_iou(a, b) for b in bx] for a in bx])
    assert np.count_nonzero((want > 0) & (want < 1)) > 300  # the sample exercises partial overlaps
    np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(got, got.T, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    yaw=st.floats(-np.pi, np.pi),
    tx=st.floats(-100, 100),
    ty=st.floats(-100, 100),
    seed=st.integers(0, 2**16),
)
def test_bev_iou_invariant_under_common_planar_motion(yaw, tx, ty, seed):
    bx = random_boxes(np.random.default_rng(seed), 6)
    moved = bx.copy()
    c, s = math.cos(yaw), math.sin(yaw)
    moved[:, 0] = c * bx[:, 0] - s * bx[:, 1] + tx
    moved[:, 1] = s * bx[:, 0] + c * bx[:, 1] + ty
    moved[:, 6] = bx[:, 6] + yaw
    np.testing.assert_allclose(ob.bev_iou(moved, moved), ob.bev_iou(bx, bx), atol=1e-8)


def test_bev_iou_degenerate_and_empty_inputs():
    a = np.array([box(), box(l=0.0)])
    iou = ob.bev_iou(a, a)
    np.testing.assert_allclose(iou, [[1.0, 0.0], [0.0, 0.0]])
    assert ob.bev_iou(np.zeros((0, 7)), a).shape == (0, 2)
    assert ob.bev_iou(a, np.zeros((0, 7))).shape == (2, 0)


# NMS.

def naive_nms(bx, scores, thr):
    order = sorted(range(len(bx)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        if all(naive_iou(bx[i], bx[j]) <= thr for j in keep):
            keep.append(i)
    return keep


def test_bev_nms_known_answer():
    bx = np.array([box(), box(cx=1.0), box(cx=10.0)])  # IoU(0, 1) = 1/3
    scores = np.array([0.9, 0.95, 0.1])
    np.testing.assert_array_equal(ob.bev_nms(bx, scores, 0.3), [1, 2])
    np.testing.assert_array_equal(ob.bev_nms(bx, scores, 0.5), [1, 0, 2])
    np.testing.assert_array_equal(ob.bev_nms(bx, np.array([0.5, 0.5, 0.5]), 0.3), [0, 2])


def test_bev_nms_matches_naive_greedy():
    rng = np.random.default_rng(3)
    bx = random_boxes(rng, 40, spread=6.0)
    scores = rng.random(40)
    for thr in (0.0, 0.15, 0.5):
        assert ob.bev_nms(bx, scores, thr).tolist() == naive_nms(bx, scores, thr)


# Points in boxes.

def test_points_in_boxes_known_answers_rotated():
    b = np.array(box(cx=3.0, cy=-1.0, cz=0.5, l=4.0, w=2.0, h=1.0, yaw=0.6))
    half = np.array([2.0, 1.0, 0.5])
    local = []
    for axis in range(3):
        for f in (0.99, 1.01, -0.99, -1.01):
            q = np.zeros(3)
            q[axis] = f * half[axis]
            local.append(q)
    local = np.array(local)
    pts = local @ ob.yaw_to_matrix(b[6]).T + b[:3]
    got = ob.points_in_boxes(pts, b[None])
    np.testing.assert_array_equal(got, np.tile([0, -1, 0, -1], 3))
    # A margin of 5 cm takes in the 1.01 points (at most 2 cm outside).
    np.testing.assert_array_equal(ob.points_in_boxes(pts, b[None], margin=0.05), 0)
    np.testing.assert_array_equal(ob.points_in_boxes(pts, b[None], margin=-0.6), -1)


def test_points_in_boxes_matches_naive_loop():
    rng = np.random.default_rng(11)
    bx = random_boxes(rng, 12)
    pts = rng.uniform([-4, -4, -1], [4, 4, 1], (600, 3))
    got = ob.points_in_boxes(pts.astype(np.float32), bx)
    want = naive_points_in_boxes(pts.astype(np.float32).astype(np.float64), bx)
    assert np.count_nonzero(want >= 0) > 100
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(ob.points_in_boxes(pts, bx, margin=0.3), naive_points_in_boxes(pts, bx, 0.3))
    mask = ob.points_in_boxes_mask(pts, bx)
    assert mask.shape == (600, 12)
    assert np.count_nonzero(mask.sum(axis=1) > 1) > 20  # overlaps exercise the nearest-centre rule
    np.testing.assert_array_equal(mask.any(axis=1), want >= 0)
    b, p = ob.box_point_pairs(pts, bx)
    np.testing.assert_array_equal(np.argwhere(mask.T), np.column_stack([b, p]))


def test_points_in_overlapping_boxes_go_to_nearest_centre():
    bx = np.array([box(cx=0.0, l=4.0), box(cx=1.0, l=4.0), box(cx=1.0, l=4.0)])
    pts = np.array([[-0.5, 0, 0], [1.4, 0, 0], [0.5, 0, 0]])
    # The last point is equidistant from boxes 0 and 1; the lower index wins.
    np.testing.assert_array_equal(ob.points_in_boxes(pts, bx), [0, 1, 0])


def test_points_in_boxes_non_finite_rows_and_empty_inputs():
    pts = np.array([[0, 0, 0], [np.nan, 0, 0], [0, np.inf, 0]], dtype=np.float32)
    np.testing.assert_array_equal(ob.points_in_boxes(pts, np.array([box()])), [0, -1, -1])
    np.testing.assert_array_equal(ob.points_in_boxes(pts, np.zeros((0, 7))), [-1, -1, -1])
    assert ob.points_in_boxes(np.zeros((0, 3)), np.array([box()])).shape == (0,)


def test_points_in_boxes_on_real_kitti_scan(shared_data):
    d = shared_data / "3dsflabelling" / "lidarKITTI_Scene_Flow_Example" / "00_pair_0"
    if not (d / "pc1_raw.npy").is_file():
        pytest.skip("KITTI example pair is absent")
    pts = np.load(d / "pc1_raw.npy")  # (120127, 3) float32, velodyne frame
    anchors = np.load(d / "anchors.npy").astype(np.float64)  # official [x, y, z, w, l, h, heading]
    # Our layout, l along the heading; the official heading 0 points the long side along +y.
    bx = np.column_stack([anchors[:, :3], anchors[:, 4], anchors[:, 3], anchors[:, 5], anchors[:, 6] + np.pi / 2])
    got = ob.points_in_boxes(pts, bx)
    # Vectorised per-box oracle; the anchors tile the plane without overlap.
    want = np.full(len(pts), -1)
    p = pts.astype(np.float64)
    for k, b in enumerate(bx):
        c, s = math.cos(b[6]), math.sin(b[6])
        d0 = p - b[:3]
        qx, qy = c * d0[:, 0] + s * d0[:, 1], -s * d0[:, 0] + c * d0[:, 1]
        inside = (np.abs(qx) <= b[3] / 2) & (np.abs(qy) <= b[4] / 2) & (np.abs(d0[:, 2]) <= b[5] / 2)
        want[inside & (want < 0)] = k
    assert 1000 < np.count_nonzero(want >= 0) < len(pts)
    np.testing.assert_array_equal(got, want)


# Tightening.

def test_tighten_boxes_shrinks_to_the_points():
    b = np.array([box(cx=2.0, cy=1.0, cz=0.0, l=6.0, w=4.0, h=3.0, yaw=0.5), box(cx=20.0)])
    rng = np.random.default_rng(0)
    local = rng.uniform([-1.0, 0.5, -0.5], [2.0, 1.5, 0.25], (200, 3))
    local[:6] = [[-1, 1, 0], [2, 1, 0], [0, 0.5, 0], [0, 1.5, 0], [0, 1, -0.5], [0, 1, 0.25]]  # the extremes
    pts = local @ ob.yaw_to_matrix(0.5).T + b[0, :3]
    assign = ob.points_in_boxes(pts, b)
    assert np.all(assign == 0)
    t = ob.tighten_boxes(pts, assign, b)
    np.testing.assert_allclose(t[0, 3:6], [3.0, 1.0, 0.75], atol=1e-12)
    np.testing.assert_allclose(ob.points_to_box_frame(t[0, :3][None], b[0])[0], [0.5, 1.0, -0.125], atol=1e-12)
    assert t[0, 6] == b[0, 6]
    np.testing.assert_array_equal(t[1], b[1])  # no points: unchanged
    assert np.all(ob.points_in_boxes(pts, t, margin=1e-9) == 0)
    floored = ob.tighten_boxes(pts, assign, b, min_size=0.9)
    np.testing.assert_allclose(floored[0, 3:6], [3.0, 1.0, 0.9], atol=1e-12)


# Bad input.

@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: ob.box_corners(np.zeros((3, 6))), "boxes must have shape"),
        (lambda: ob.box_corners(np.array([box(l=-1.0)])), "negative sizes"),
        (lambda: ob.bev_iou(np.array([box(yaw=np.nan)]), np.zeros((0, 7))), "non-finite"),
        (lambda: ob.points_in_boxes(np.zeros((4, 2)), np.array([box()])), "points must have shape"),
        (lambda: ob.points_in_boxes(np.zeros((4, 3)), np.array([box()]), margin=np.nan), "margin"),
        (lambda: ob.bev_nms(np.array([box()]), np.zeros(2), 0.5), "scores must have shape"),
        (lambda: ob.bev_nms(np.array([box()]), np.zeros(1), 1.5), "iou_threshold"),
        (lambda: ob.tighten_boxes(np.zeros((2, 3)), np.array([0, 3]), np.array([box()])), "point_box values"),
        (lambda: ob.tighten_boxes(np.zeros((2, 3)), np.zeros(2), np.array([box()])), "integer array"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_a_shared_point_tree_gives_the_same_answers():
    from sfl_core.ops.boxes import PointTree, box_point_pairs, points_in_boxes, points_in_boxes_mask

    rng = np.random.default_rng(7)
    pts = rng.uniform(-10, 10, (3000, 3))
    pts[::97] = np.nan  # non-finite rows stay outside every box
    boxes = np.c_[rng.uniform(-8, 8, (20, 3)), rng.uniform(0.5, 4, (20, 3)), rng.uniform(-3, 3, 20)]
    tree = PointTree(pts)
    for margin in (0.0, 0.3, -0.2):
        np.testing.assert_array_equal(points_in_boxes(tree, boxes, margin=margin),
                                      points_in_boxes(pts, boxes, margin=margin))
        np.testing.assert_array_equal(points_in_boxes_mask(tree, boxes, margin=margin),
                                      points_in_boxes_mask(pts, boxes, margin=margin))
        for a, b in zip(box_point_pairs(tree, boxes, margin=margin), box_point_pairs(pts, boxes, margin=margin)):
            np.testing.assert_array_equal(a, b)
    assert (points_in_boxes(tree, boxes) >= 0).any()


def test_grown_box_is_the_smallest_box_of_the_same_heading_holding_box_and_points():
    rng = np.random.default_rng(3)
    for _ in range(20):
        b = np.r_[rng.uniform(-10, 10, 2), rng.uniform(0, 1), rng.uniform(1, 5, 3), rng.uniform(-np.pi, np.pi)]
        pts = b[:3] + rng.normal(0, 3, (rng.integers(1, 30), 3))
        g = ob.grown_box(b, pts)
        assert g[6] == b[6]
        # Naive oracle: the extremes of the box's corners and the points, in the box's own axes.
        local = ob.points_to_box_frame(np.vstack([ob.box_corners(b[None])[0], pts]), b)
        np.testing.assert_allclose(g[3:6], np.ptp(local, axis=0), atol=1e-9)
        inside = ob.points_in_boxes(np.vstack([pts, ob.box_corners(b[None])[0]]), g[None], margin=1e-6)
        assert (inside == 0).all()
    np.testing.assert_allclose(ob.grown_box(b, np.zeros((0, 3))), b)
