"""Single labeller steps against known answers: the bounded distance, box completion, vertical
offsets and the off-plane part of the ego polish."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sfl_core.labeller.distance import plane_residual
from sfl_core.labeller.flow import _faces_across, assign_points, complete_boxes, ground_rises, vertical_offsets
from sfl_core.ops import NNIndex, make_transform, so3_exp, yaw_rotation
from sfl_core.pipeline import off_plane_part
from sfl_core.preprocess import estimate_normals


def naive_residual(pts, tgt, nrm, *, mix, tau, slack):
    """The distance of ``plane_residual`` with an unbounded neighbour search (the oracle)."""
    _, idx = cKDTree(tgt).query(pts)
    d = pts - tgt[idx]
    along = (d * nrm[idx]).sum(1)
    full = (d * d).sum(1)
    beyond = np.maximum(np.sqrt(np.maximum(full - along**2, 0)) - slack, 0)
    return np.minimum(np.sqrt(along**2 + beyond**2 + mix * full), tau)


@pytest.mark.parametrize("tau,slack", [(0.5, 0.2), (0.3, 0.0), (0.2, 0.5)])
def test_bounded_search_gives_the_unbounded_distance(tau, slack):
    rng = np.random.default_rng(0)
    tgt = rng.uniform(-5, 5, (2000, 3))
    nrm = rng.normal(size=(2000, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = rng.uniform(-6, 6, (3000, 3))  # many far from any target point
    got = plane_residual(pts, NNIndex(tgt), nrm, mix=0.01, tau=tau, slack=slack)
    np.testing.assert_allclose(got, naive_residual(pts, tgt, nrm, mix=0.01, tau=tau, slack=slack), atol=1e-12)
    assert (got == tau).any() and (got < tau).any()


def vehicle(rng, x0, length=4.5, gap=(1.8, 2.4), n=2000):
    """Rear face and roof of a car, and the side of its front half, with a gap across roof and
    side (a windscreen and a window pillar the LiDAR does not return)."""
    rear = np.c_[np.full(n // 2, x0), rng.uniform(-0.9, 0.9, n // 2), rng.uniform(-1.5, -0.2, n // 2)]
    u = rng.uniform(0, length, n)
    u = u[(u < gap[0]) | (u > gap[1])][: n // 2]
    roof = np.c_[x0 + u, rng.uniform(-0.9, 0.9, len(u)), np.full(len(u), -0.2)]
    side = np.c_[x0 + rng.uniform(gap[1], length, n // 4), np.full(n // 4, -0.9), rng.uniform(-1.5, -0.2, n // 4)]
    return np.vstack([rear, roof, side])


def test_completion_joins_the_far_half_that_moves_with_the_box_but_not_a_static_neighbour():
    rng = np.random.default_rng(1)
    car = vehicle(rng, 10.0)
    post = np.c_[rng.uniform(15.6, 15.8, 300), rng.uniform(-0.1, 0.1, 300), rng.uniform(-1.5, 0.5, 300)]
    src = np.vstack([car, post])
    motion = np.array([1.0, 0.0, 0.0])
    moved_car = car + motion
    tgt = np.vstack([moved_car, post])  # the car moved 1 m, the post stayed
    index = NNIndex(tgt)
    nrm = estimate_normals(tgt.astype(np.float32), knn=15)
    ego = np.eye(4)
    box_T = make_transform(np.eye(3), motion)[None]
    box = np.array([[10.9, 0.0, -0.85, 1.8, 1.9, 1.4, 0.0]])  # only the near half of the car

    def cost(p):
        return plane_residual(p, index, nrm, mix=0.01, tau=0.5)

    kept = np.array([True])
    plain = complete_boxes(src, box, kept, eps=0.3, min_share=0.3, max_size=(12, 3.5, 4.5))
    assert plain[0, 3] < 2.5  # the far half is a separate piece lying outside the box
    grown = complete_boxes(src, box, kept, eps=0.3, min_share=0.3, max_size=(12, 3.5, 4.5),
                           box_T=box_T, ego_T=ego, cost=cost)
    assert 4.3 < grown[0, 3] < 4.8  # the whole car
    lo = grown[0, 0] - grown[0, 3] / 2
    hi = grown[0, 0] + grown[0, 3] / 2
    assert lo < 10.05 and 14.4 < hi < 15.5  # but not the post at 15.7
    # A box that is not kept is left alone.
    np.testing.assert_array_equal(complete_boxes(src, box, np.array([False]), eps=0.3, min_share=0.3,
                                                 max_size=(12, 3.5, 4.5)), box)


def end_on_car(x0: float, shift: float = 0.0, length: float = 4.6) -> np.ndarray:
    """A car seen from behind by a lidar at the origin, as the lidar samples it: a dense rear face
    at ``x0 + shift``, and on its side and roof only scan columns and rings at fixed positions
    (x = 10.6, 11.3, ...; the same positions whatever the car's shift, as far as it covers them)."""
    zz, yy = np.meshgrid(np.linspace(-1.5, -0.2, 14), np.linspace(-0.9, 0.9, 19))
    rear = np.c_[np.full(zz.size, x0 + shift), yy.ravel(), zz.ravel()]
    cols = [x for x in np.arange(10.6, 16.0, 0.7) if x0 + shift < x <= x0 + shift + length]
    side = np.vstack([np.c_[np.full(14, x), np.full(14, -0.9), np.linspace(-1.5, -0.2, 14)] for x in cols])
    rings = [x for x in (11.9, 13.9) if x0 + shift < x <= x0 + shift + length]
    roof = np.vstack([np.c_[np.full(19, x), np.linspace(-0.9, 0.9, 19), np.full(19, -0.2)] for x in rings])
    return np.vstack([rear, side, roof])


def _scene(with_wall: bool):
    src = end_on_car(10.0)
    tgt = end_on_car(10.0, shift=1.0)  # the car moved 1 m along +x
    if with_wall:  # a static board across the lane, 2.5 m beyond the rear face
        zz, yy = np.meshgrid(np.linspace(-1.5, -0.2, 14), np.linspace(-0.8, 0.8, 17))
        wall = np.c_[np.full(zz.size, 12.5), yy.ravel(), zz.ravel()]
        src, tgt = np.vstack([src, wall]), np.vstack([tgt, wall])
    index = NNIndex(tgt)
    nrm = estimate_normals(tgt.astype(np.float32), knn=10)

    def cost(p):
        return plane_residual(p, index, nrm, mix=0.01, tau=0.5)

    box = np.array([[10.05, 0.0, -0.85, 0.3, 1.9, 1.4, 0.0]])  # what the motion showed: the rear face
    return src, box, cost


@pytest.mark.parametrize("with_wall", [False, True])
def test_completion_takes_the_sides_beyond_the_far_end_unless_a_face_there_contradicts_the_motion(with_wall):
    src, box, cost = _scene(with_wall)
    kw = dict(eps=0.3, min_share=0.3, max_size=(12, 3.5, 4.5), reach=4.5, box_T=make_transform(np.eye(3), [1.0, 0, 0])[None],
              ego_T=np.eye(4), cost=cost)
    kept = np.array([True])
    # Beyond the first column (which the moved rear face uncovers), the side columns and roof
    # rings fit the target as well or better unmoved, so neither the pieces nor the motion test
    # claim them.
    plain = complete_boxes(src, box, kept, **kw)
    assert plain[0, 3] < 0.8
    grown = complete_boxes(src, box, kept, headings=np.array([0.0]), extend_length=5.0, **kw)
    if with_wall:
        np.testing.assert_allclose(grown, plain)  # the board does not move with the car: nothing joins
    else:
        lo, hi = grown[0, 0] - grown[0, 3] / 2, grown[0, 0] + grown[0, 3] / 2
        assert lo == pytest.approx(10.0, abs=0.01) and hi == pytest.approx(14.1, abs=0.01)  # the last column
        assert grown[0, 4] == pytest.approx(1.8, abs=0.01)
    # Without a heading (a static box) or with extension off, nothing is extended.
    np.testing.assert_allclose(complete_boxes(src, box, kept, extend_length=5.0, **kw), plain)
    np.testing.assert_allclose(complete_boxes(src, box, kept, headings=np.array([0.0]), **kw), plain)


def test_faces_across_finds_planar_faces_along_a_direction_not_scan_lines():
    src, _, _ = _scene(with_wall=True)
    rows = np.arange(len(src))
    faces = _faces_across(src, rows, np.array([1.0, 0.0, 0.0]))
    across = np.isclose(src[:, 0], 10.0) | np.isclose(src[:, 0], 12.5)
    assert faces[across].mean() > 0.95  # the rear face and the board
    away = (np.abs(src[:, 0] - 10.0) > 0.5) & (np.abs(src[:, 0] - 12.5) > 0.5)
    # Columns and rings have no defined normal (except where a ring meets a column, which spans
    # a plane across).
    assert away.sum() > 50 and faces[away].mean() < 0.15
    assert _faces_across(src, rows, np.array([0.0, 1.0, 0.0])).mean() < 0.1  # nothing faces sideways


def test_overlapping_kept_boxes_share_rows_by_fit_not_by_nearest_centre():
    # Two vehicles' boxes overlap at x in [11.5, 12]; B's rear face at x = 11.7 is nearer A's
    # centre, but it moved with B.
    zz, yy = np.meshgrid(np.linspace(-1.5, -0.2, 10), np.linspace(-0.9, 0.9, 10))
    face = lambda x: np.c_[np.full(zz.size, x), yy.ravel(), zz.ravel()]  # noqa: E731
    src = np.vstack([face(10.0), face(11.7)])  # A's face, B's face
    tgt = np.vstack([face(11.0), face(10.7)])  # A moved +1 m, B moved -1 m
    index = NNIndex(tgt)
    nrm = estimate_normals(tgt.astype(np.float32), knn=10)

    def cost(p):
        return plane_residual(p, index, nrm, mix=0.01, tau=0.5)

    boxes = np.array([[10.0, 0, -0.85, 4.0, 2.0, 1.4, 0.0], [13.5, 0, -0.85, 4.0, 2.0, 1.4, 0.0]])
    box_T = np.stack([make_transform(np.eye(3), [1.0, 0, 0]), make_transform(np.eye(3), [-1.0, 0, 0])])
    valid, ground, kept = np.ones(len(src), bool), np.zeros(len(src), bool), np.array([True, True])
    nearest = assign_points(src, valid, ground, boxes, kept, margin=0.0)
    assert (nearest == 0).all()  # by centre distance B's face goes to A
    by_fit = assign_points(src, valid, ground, boxes, kept, margin=0.0, box_T=box_T, cost=cost)
    assert (by_fit[:100] == 0).all() and (by_fit[100:] == 1).all()


def test_vertical_offsets_fit_a_rise_seen_by_up_facing_surfaces_only():
    rng = np.random.default_rng(2)
    car = vehicle(rng, 10.0, gap=(2.0, 2.0))
    rear_only = car[np.isclose(car[:, 0], 10.0)]
    box = np.array([[12.25, 0.0, -0.85, 4.6, 1.9, 1.4, 0.0]])
    T = make_transform(np.eye(3), np.array([1.0, 0.0, 0.0]))[None]
    for pts, rise, want in ((car, 0.06, 0.06), (rear_only, 0.06, 0.0)):
        tgt = pts + np.array([1.0, 0.0, rise])
        index = NNIndex(tgt)
        nrm = estimate_normals(tgt.astype(np.float32), knn=15)
        got = vertical_offsets(pts, box, T, np.array([True]), index, nrm)
        assert abs(got[0] - want) < 0.01
    assert vertical_offsets(car, box, T, np.array([False]), index, nrm)[0] == 0.0


def test_off_plane_part_keeps_roll_pitch_and_height_only():
    planar = make_transform(yaw_rotation(0.2), np.array([0.5, -0.3, 0.0]))
    np.testing.assert_allclose(off_plane_part(planar), np.eye(4), atol=1e-12)
    tilt = make_transform(so3_exp(np.array([0.01, -0.02, 0.0])), np.array([0.0, 0.0, 0.04]))
    np.testing.assert_allclose(off_plane_part(tilt), tilt, atol=5e-4)  # less its 1e-4 of yaw
    # A polish correction is small: a few mrad of yaw with cm of shift on top of the tilt.
    small = make_transform(yaw_rotation(0.004), np.array([0.02, -0.01, 0.0]))
    got = off_plane_part(tilt @ small)
    assert np.allclose(got[:2, 3], 0) and abs(got[2, 3] - 0.04) < 1e-3
    assert abs(np.arctan2(got[1, 0], got[0, 0])) < 1e-4
    np.testing.assert_allclose(got[:3, :3], tilt[:3, :3], atol=1e-4)


def test_ground_rises_follow_the_road_gradient():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-30, 30, (20000, 2))
    grad = np.array([0.03, -0.015])
    ground = np.c_[xy, xy @ grad - 1.7]
    # The road under the cars is hidden from the sensor: cut a hole around each one.
    boxes = np.array([[12.0, 3.0, -1.0, 4.5, 1.9, 1.5, 0.0], [-8.0, -4.0, -1.0, 4.5, 1.9, 1.5, 0.0]])
    for b in boxes:
        ground = ground[np.hypot(ground[:, 0] - b[0], ground[:, 1] - b[1]) > 3.0]
    ego = make_transform(yaw_rotation(0.01), np.array([1.0, 0.1, 0.0]))
    moves = np.array([[1.2, -0.1, 0.0], [-0.8, 0.3, 0.0]])
    box_T = np.stack([make_transform(np.eye(3), m) @ ego for m in moves])
    got = ground_rises(boxes, box_T, ego, np.array([True, True]), ground)
    np.testing.assert_allclose(got, moves[:, :2] @ grad, atol=2e-3)
    assert ground_rises(boxes, box_T, ego, np.array([True, False]), ground)[1] == 0.0
    # No road around a box: no rise.
    assert ground_rises(boxes, box_T, ego, np.array([True, True]), ground[:10]).tolist() == [0.0, 0.0]
