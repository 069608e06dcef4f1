"""Single labeller steps against known answers: the bounded distance, box completion, vertical
offsets and the off-plane part of the ego polish."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sfl_core.labeller.config import KeepConfig
from sfl_core.labeller.distance import plane_residual
from sfl_core.labeller.ego import off_plane_part
from sfl_core.labeller.flow import ground_rises, vertical_offsets
from sfl_core.labeller.keep import _faces_across, assign_points, complete_boxes, lowest_rows
from sfl_core.ops import NNIndex, make_transform, so3_exp, yaw_rotation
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
    cfg = dataclasses.replace(KeepConfig(), complete_eps=0.3, complete_share=0.3, max_size=(12, 3.5, 4.5),
                              complete_length=0.0)
    plain = complete_boxes(src, box, kept, cfg)
    assert plain[0, 3] < 2.5  # the far half is a separate piece lying outside the box
    grown = complete_boxes(src, box, kept, cfg, box_T=box_T, ego_T=ego, cost=cost)
    assert 4.3 < grown[0, 3] < 4.8  # the whole car
    lo = grown[0, 0] - grown[0, 3] / 2
    hi = grown[0, 0] + grown[0, 3] / 2
    assert lo < 10.05 and 14.4 < hi < 15.5  # but not the post at 15.7
    # A box that is not kept is left alone.
    np.testing.assert_array_equal(complete_boxes(src, box, np.array([False]), cfg), box)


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
    cfg = dataclasses.replace(KeepConfig(), complete_eps=0.3, complete_share=0.3, max_size=(12, 3.5, 4.5),
                              complete_reach=4.5, complete_length=0.0)
    extending = dataclasses.replace(cfg, complete_length=5.0)
    kw = dict(box_T=make_transform(np.eye(3), [1.0, 0, 0])[None], ego_T=np.eye(4), cost=cost)
    kept = np.array([True])
    # Beyond the first column (which the moved rear face uncovers), the side columns and roof
    # rings fit the target as well or better unmoved, so neither the pieces nor the motion test
    # claim them.
    plain = complete_boxes(src, box, kept, cfg, **kw)
    assert plain[0, 3] < 0.8
    grown = complete_boxes(src, box, kept, extending, headings=np.array([0.0]), **kw)
    if with_wall:
        np.testing.assert_allclose(grown, plain)  # the board does not move with the car: nothing joins
    else:
        lo, hi = grown[0, 0] - grown[0, 3] / 2, grown[0, 0] + grown[0, 3] / 2
        assert lo == pytest.approx(10.0, abs=0.01) and hi == pytest.approx(14.1, abs=0.01)  # the last column
        assert grown[0, 4] == pytest.approx(1.8, abs=0.01)
    # Without a heading (a static box) or with extension off, nothing is extended.
    np.testing.assert_allclose(complete_boxes(src, box, kept, extending, **kw), plain)
    np.testing.assert_allclose(complete_boxes(src, box, kept, cfg, headings=np.array([0.0]), **kw), plain)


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


def naive_hidden(pts, normals, source_cos, sensor, lo, hi, min_cos, drop):
    """Row-by-row reading of ``hidden_from_sensor`` (the oracle)."""
    out = []
    B = len(lo)
    for p, n, was in zip(pts, normals, source_cos):
        ray = np.asarray(sensor) - p
        cos = float(n @ ray / np.linalg.norm(ray))
        el = np.degrees(np.arcsin((p[2] - sensor[2]) / np.linalg.norm(ray)))
        az = np.degrees(np.arctan2(p[1] - sensor[1], p[0] - sensor[0]))
        sector = int(np.floor((az + 180.0) / 360.0 * B)) % B
        out.append((cos < min_cos and cos < was - drop) or el < np.degrees(lo[sector]) or el > np.degrees(hi))
    return np.array(out)


def test_hidden_points_numpy_and_torch_agree_with_a_naive_reading():
    import torch

    from sfl_core.labeller.distance import hidden_from_sensor
    from sfl_core.labeller.config import OptimizeConfig
    from sfl_core.labeller.optimize import _hidden

    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, (4000, 3)) * [1, 1, 0.1]
    normals = rng.normal(size=(4000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    was = rng.uniform(-0.2, 1.0, 4000)
    sensor = np.array([1.35, 0.0, 1.58])
    lo = np.radians(rng.uniform(-30, -10, 36))
    hi = np.radians(5.0)
    want = naive_hidden(pts, normals, was, sensor, lo, hi, 0.05, 0.0)
    assert 0.2 < want.mean() < 0.8
    got = hidden_from_sensor(pts, normals, sensor=sensor, fov=(lo, hi), min_cos=0.05, source_cos=was)
    np.testing.assert_array_equal(got, want)
    f32 = torch.float32
    got_t = _hidden(torch.as_tensor(pts, dtype=f32), torch.as_tensor(normals, dtype=f32),
                    torch.as_tensor(sensor, dtype=f32), (torch.as_tensor(lo, dtype=f32), hi),
                    OptimizeConfig(hidden_drop=0.0, hidden_cos=0.05), torch.as_tensor(was, dtype=f32)).numpy()
    assert (got_t != want).mean() < 0.002  # float32 rounding at the thresholds


def test_a_face_turned_away_or_moved_below_the_field_of_view_is_hidden_a_grazing_one_is_not():
    from sfl_core.labeller.distance import facing_cosine, hidden_from_sensor

    sensor = np.zeros(3)
    fov = (np.full(8, np.radians(-25.0)), np.radians(3.0))
    # The rear face of a car 2 m ahead and 3 m to the left, facing the sensor ...
    rear = np.array([[2.0, 3.0, -0.5]])
    n = np.array([[-1.0, 0.0, 0.0]])
    was = facing_cosine(rear, n, sensor)
    assert was[0] > 0.5
    kw = dict(sensor=sensor, fov=fov, min_cos=0.05, source_cos=was)
    assert not hidden_from_sensor(rear, n, **kw)[0]
    # ... after overtaking it by 3 m the sensor sees that face from behind: hidden.
    assert hidden_from_sensor(rear - [3.0, 0, 0], n, **kw)[0]
    # A point moved below the lowest elevation seen in its direction is hidden (-30 deg < -25).
    low = np.array([[2.0, 0.0, -2.0 * np.tan(np.radians(30.0))]])
    up = np.array([[-1.0, 0.0, 0.0]])
    assert hidden_from_sensor(low, up, sensor=sensor, fov=fov, min_cos=0.05, source_cos=np.array([1.0]))[0]
    assert not hidden_from_sensor(low, up, sensor=sensor, fov=None, min_cos=0.05, source_cos=np.array([1.0]))[0]
    # A roof seen at a grazing angle in the source stays visible when the motion does not turn
    # it further away (here: towards the sensor), or by less than ``drop``.
    roof = np.array([[20.0, 0.0, -0.2]])
    flat = np.array([[0.0, 0.0, 1.0]])
    was = facing_cosine(roof, flat, sensor)
    assert 0 < was[0] < 0.05
    closer, farther = roof - [0.5, 0, 0], roof + [0.5, 0, 0]
    assert not hidden_from_sensor(closer, flat, sensor=sensor, fov=fov, min_cos=0.05, source_cos=was)[0]
    assert hidden_from_sensor(closer, flat, sensor=sensor, fov=fov, min_cos=0.05)[0]
    assert hidden_from_sensor(farther, flat, sensor=sensor, fov=fov, min_cos=0.05, source_cos=was)[0]
    assert not hidden_from_sensor(farther, flat, sensor=sensor, fov=fov, min_cos=0.05, source_cos=was, drop=0.01)[0]


def test_vertical_fov_is_the_lowest_elevation_per_sector():
    from sfl_core.labeller.distance import vertical_fov

    rng = np.random.default_rng(4)
    az = rng.uniform(-np.pi, np.pi, 20000)
    el = np.radians(rng.uniform(-25.0, 2.0, 20000))
    # Behind the sensor (|azimuth| > 150 deg) the ego's own body hides everything below -15 deg.
    rear = np.abs(az) > np.radians(150)
    el[rear] = np.radians(rng.uniform(-15.0, 2.0, rear.sum()))
    r = rng.uniform(5, 40, 20000)
    pts = np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)] + [1.0, 0.0, 1.5]
    lo, hi = vertical_fov(pts, (1.0, 0.0, 1.5), bins=36, margin_deg=0.0)
    assert lo.shape == (36,)
    centres = np.radians(-180 + 10 * np.arange(36) + 5)
    np.testing.assert_allclose(np.degrees(lo[np.abs(centres) > np.radians(160)]), -15.0, atol=0.3)
    np.testing.assert_allclose(np.degrees(lo[np.abs(centres) < np.radians(140)]), -25.0, atol=0.3)
    assert np.degrees(hi) == pytest.approx(2.0, abs=0.05)
    assert vertical_fov(pts[:50], (0, 0, 0)) is None


def test_retightening_the_kept_boxes_does_not_let_the_others_compete_again():
    from sfl_core.labeller.keep import select_boxes

    rng = np.random.default_rng(5)
    car = np.c_[rng.uniform(-2.2, 2.2, 3000), rng.uniform(-1.0, 1.0, 3000), rng.uniform(-1.5, 0.0, 3000)]
    # Two boxes over the same car; after completion the second (dropped before) has grown too.
    boxes = np.array([[0.0, 0, -0.75, 4.6, 2.2, 1.6, 0.0], [1.0, 0, -0.75, 2.8, 2.2, 1.6, 0.0]])
    prob = np.array([0.99, 0.99])
    cfg = KeepConfig(min_points=10)
    free, tight_free, _ = select_boxes(car, boxes, prob, cfg)
    kept, tight, _ = select_boxes(car, boxes, prob, cfg, only=np.array([True, False]))
    assert kept.tolist() == [True, False]
    assert tight[0, 3] == pytest.approx(4.4, abs=0.05)  # the whole car
    # Unrestricted, the second box splits the car with the first, both stay, each with a part.
    assert free.all() and tight_free[0, 3] < 3.0


def test_observability_margin_reaches_a_face_just_outside_the_box():
    from sfl_core.labeller.keep import observed_motion

    zz, yy = np.meshgrid(np.linspace(-1.5, -0.2, 12), np.linspace(-0.9, 0.9, 15))
    face = np.c_[np.full(zz.size, 10.0), yy.ravel(), zz.ravel()]
    normals = np.tile([-1.0, 0.0, 0.0], (len(face), 1))
    tgt = face + [1.0, 0.0, 0.0]  # moved 1 m along +x
    index = NNIndex(tgt)
    nrm = np.tile([-1.0, 0.0, 0.0], (len(tgt), 1)).astype(np.float32)

    def cost(p):
        return plane_residual(p, index, nrm, mix=0.01, tau=0.5)

    box = np.array([[10.4, 0.0, -0.85, 0.4, 2.0, 1.4, 0.0]])  # ends 0.2 m past the face
    box_T = make_transform(np.eye(3), [1.0, 0.0, 0.0])[None]
    kw = dict(step=0.3, min_rise=1.5)
    np.testing.assert_array_equal(observed_motion(face, normals, box, box_T, np.eye(4), cost, **kw), [[0.0, 0.0]])
    seen = observed_motion(face, normals, box, box_T, np.eye(4), cost, margin=0.3, **kw)
    np.testing.assert_allclose(seen, [[1.0, 0.0]], atol=1e-6)


def test_lowest_rows_take_a_pedestrians_feet_under_its_box_and_nothing_beside_it():
    # A pedestrian's box fitted to its rows above a 0.15 m cut: bottom at 0.15 m over a ground at 0.
    box = np.array([[5.0, 2.0, 0.95, 0.6, 0.5, 1.6, 0.0]])
    pts = np.array([
        [5.0, 2.0, 0.05],   # a foot the ground fit left: joins
        [5.1, 1.9, 0.10],   # another, not ground either: joins
        [5.0, 2.1, 0.02],   # a foot the ground fit took: joins
        [5.0, 2.0, -0.30],  # 0.45 m under the box, beyond the 0.3 m reach: stays
        [6.5, 2.0, 0.05],   # low, but 1.5 m beside the box: stays
        [5.0, 2.0, 0.05],   # under the box but already another box's: stays
        [5.0, 2.0, 0.90],   # inside the box, not ground: the movers pass left it out on purpose
    ], dtype=np.float32)
    ground = np.array([False, False, True, True, False, False, False])
    free = np.array([True, True, True, True, True, False, True])
    got = lowest_rows(pts, free, ground, box, margin=0.1, reach=0.3)
    assert got.tolist() == [0, 0, 0, -1, -1, -1, -1]
    # The ground-only rule alone (what the pipeline had before) leaves the non-ground feet behind.
    before = assign_points(pts, free & ground, ground, box, np.ones(1, bool), margin=0.1, ground_reach=0.3)
    assert before.tolist() == [-1, -1, 0, -1, -1, -1, -1]
