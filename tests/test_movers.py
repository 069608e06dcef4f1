"""The full-resolution pass for the movers the box optimisation leaves (sfl_core.labeller.movers)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sfl_core.labeller.anchors import fit_rectangle
from sfl_core.labeller.config import MoversConfig, resolve_labeller_config
from sfl_core.labeller.movers import (
    _batched_shift_icp,
    _dense_candidates,
    _face_moves,
    _GroundHeight,
    _join_moving,
    _left_behind,
    _moving_part,
    _object_rows,
    _observed_shift,
    _plausible,
    _point_shift,
    _refit,
    _register,
    _slide,
    _staged_icp,
    _Views,
)
from sfl_core.ops import NNIndex, points_in_boxes


def _without_movers(cfg):
    return dataclasses.replace(cfg, movers=dataclasses.replace(cfg.movers, enabled=False))


def _instance_epe(pair, fit, instance, *, min_rows: int = 100) -> float:
    from sfl_core.metrics import evaluation_mask

    rows = evaluation_mask(pair.pc1, ground=pair.ground1) & (pair.instances == instance)
    assert rows.sum() >= min_rows
    return float(np.linalg.norm(fit.flow[rows] - pair.flow[rows], axis=1).mean())


@pytest.mark.slow
def test_a_walking_pedestrian_the_boxes_miss_is_found_and_a_wrong_small_box_is_refitted():
    import torch

    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import simulate_pair

    torch.set_num_threads(1)
    cfg = resolve_labeller_config("kitti")
    # Urban seed 0, pedestrian 9: 339 rows walking 0.16 m per scan that no box takes.
    sim = simulate_pair("urban", seed=0)
    assert sim.object_classes[9] == 16 and sim.moving[9]
    assert _instance_epe(sim.pair, estimate(sim.pair, _without_movers(cfg)), 9) > 0.1
    fit = estimate(sim.pair, cfg)
    assert _instance_epe(sim.pair, fit, 9) < 0.05 and fit.info["n_movers"] >= 1
    # Pedestrian 10 of the same scene: 18 rows at 13 m walking 0.18 m, whose dozen normals mix
    # its sides; registered point to point, it walks (it stood still before that registration).
    assert sim.object_classes[10] == 16 and sim.moving[10]
    assert _instance_epe(sim.pair, fit, 10, min_rows=15) < 0.05
    # Urban seed 1, pedestrian 9: the optimiser's own box moves it 2.8 m (matched to another
    # object); registered again at full resolution with a pedestrian's speed limit, it walks.
    sim = simulate_pair("urban", seed=1)
    assert _instance_epe(sim.pair, estimate(sim.pair, _without_movers(cfg)), 9) > 1.0
    assert _instance_epe(sim.pair, estimate(sim.pair, cfg), 9) < 0.05


@pytest.mark.slow
def test_cars_passing_beside_the_sensor_and_far_fast_ones_are_found():
    import torch

    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import simulate_pair

    torch.set_num_threads(1)
    cfg = resolve_labeller_config("kitti")
    # Urban seed 9, car 3: 24k rows passing 2.7 m beside the sensor at 1.39 m per scan, of which
    # the lidar sees only the side (one face 5 m long, 0.15 m thick); no box takes it, and its
    # motion along itself shows only at its ends.
    sim = simulate_pair("urban", seed=9)
    assert sim.object_classes[3] == 18 and sim.moving[3]
    fit = estimate(sim.pair, cfg)
    assert _instance_epe(sim.pair, fit, 3) < 0.1  # 1.39 with the car left standing
    # Car 2 of the same scene: 105 rows at 15 m, 0.79 m per scan, so far from every target row
    # that the screen's ICP has no neighbour to start from; the verification's grid finds it.
    assert sim.object_classes[2] == 18 and sim.moving[2]
    assert _instance_epe(sim.pair, fit, 2) < 0.1  # 0.79 left standing
    # Urban seed 18, car 1: 7.8k rows at 6 m, 1.16 m per scan, whose 60 screened rows gain 0.016
    # (all of them 0.032): the screen's lower bar sends it on to the verification.
    sim = simulate_pair("urban", seed=18)
    assert sim.object_classes[1] == 18 and sim.moving[1]
    assert _instance_epe(sim.pair, estimate(sim.pair, cfg), 1) < 0.1


@pytest.mark.slow
def test_a_scene_where_nothing_moves_gets_no_movers():
    import torch

    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import SCENE_PRESETS, simulate_pair

    torch.set_num_threads(1)
    still = dataclasses.replace(SCENE_PRESETS["benchmark"], name="still", n_moving=(0, 0), n_pedestrians=(0, 0))
    for seed in (0, 1):
        fit = estimate(simulate_pair(still, seed=seed).pair, "kitti")
        assert fit.info["n_movers"] == 0 and not fit.dynamic.any()


def _plane_points(rng, centre, normal, size=1.0, n=200):
    """Points on a square patch of a plane through ``centre`` with unit ``normal``."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [0.0, 0.0, 1.0]) if abs(normal[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-size / 2, size / 2, (2, n))
    return np.asarray(centre) + a[:, None] * u + b[:, None] * v


def test_batched_shift_icp_recovers_each_groups_own_shift():
    rng = np.random.default_rng(0)
    # Two objects, each a corner of two faces (x and y normals), moved by different shifts.
    objs, targets, normals = [], [], []
    for centre, shift in (((5.0, 0.0, 0.0), (0.12, -0.05)), ((0.0, 8.0, 0.0), (-0.3, 0.2))):
        faces = [(np.array(centre) + [0.5, 0, 0], (1, 0, 0)), (np.array(centre) + [0, 0.5, 0], (0, 1, 0))]
        src = np.vstack([_plane_points(rng, c, nrm) for c, nrm in faces])
        objs.append(src)
        targets.append(src + [shift[0], shift[1], 0.0])
        normals.append(np.vstack([np.tile(nrm, (200, 1)) for _, nrm in faces]))
    pts = np.vstack(objs)
    group = np.repeat([0, 1], [len(o) for o in objs])
    index = NNIndex(np.vstack(targets))
    shift = _batched_shift_icp(pts, group, np.zeros((2, 2)), index, np.vstack(normals).astype(float))
    np.testing.assert_allclose(shift, [[0.12, -0.05], [-0.3, 0.2]], atol=0.01)


def test_staged_icp_is_planar_icp_and_skips_a_start_on_an_earlier_path():
    from sfl_core.ops.planar_icp import planar_icp

    rng = np.random.default_rng(3)
    # A corner (x and y faces) moved by (0.2, -0.1): every start near it ends at that shift.
    faces = [((5.5, 0.0, 0.0), (1, 0, 0)), ((5.0, 0.5, 0.0), (0, 1, 0))]
    src = np.vstack([_plane_points(rng, c, nrm) for c, nrm in faces])
    normals = np.vstack([np.tile(nrm, (200, 1)) for _, nrm in faces]).astype(float)
    index = NNIndex(src + [0.2, -0.1, 0.0])
    centre = np.array([5.0, 0.0, 0.0])
    paths = []
    first = _staged_icp(src, index, normals, centre, np.zeros(3), True, paths)
    whole = planar_icp(src, index, normals, centre=centre, init=np.zeros(3), distances=(0.5, 0.25, 0.1),
                       iterations=10, tol=1e-4, fit_yaw=True)
    np.testing.assert_array_equal(first, whole)  # stage by stage is the one call
    np.testing.assert_allclose(first, [0.0, 0.2, -0.1], atol=2e-3)
    assert len(paths) == 1 and len(paths[0]) == 4  # the start and each stage's end
    # A start within 2 cm, a farther one and one turned that fall onto the first path after a
    # stage are skipped; each, registered alone, ends where the first did.
    for start in ([0.0, 0.01, 0.01], [0.0, 0.1, 0.05], [0.05, 0.0, 0.0]):
        assert _staged_icp(src, index, normals, centre, np.array(start), True, paths) is None
        alone = _staged_icp(src, index, normals, centre, np.array(start), True, [])
        np.testing.assert_allclose(alone, first, atol=2e-3)
    assert len(paths) == 1
    # A start that ends elsewhere (the shift alone, away from the corner's pull) is registered.
    far = _staged_icp(src, index, normals, centre, np.array([0.0, 3.0, 3.0]), True, paths)
    assert far is not None and len(paths) == 2 and np.abs(far - first).max() > 1.0


def test_observed_shift_drops_what_a_single_face_cannot_show():
    rng = np.random.default_rng(1)
    face = _plane_points(rng, (10.0, 0.0, 0.0), (1.0, 0.0, 0.0), size=2.0, n=400)  # a face across x
    index = NNIndex(face)
    normals = np.tile([1.0, 0.0, 0.0], (len(face), 1))
    out = _observed_shift(face, index, normals, np.array([0.3, 0.4]), MoversConfig())
    np.testing.assert_allclose(out, [0.3, 0.0], atol=1e-9)  # along the face (y) is not observed
    corner = np.vstack([face, _plane_points(rng, (10.0, 1.0, 0.0), (0.0, 1.0, 0.0), size=2.0, n=400)])
    cn = np.vstack([normals, np.tile([0.0, 1.0, 0.0], (400, 1))])
    out = _observed_shift(corner, NNIndex(corner), cn, np.array([0.3, 0.4]), MoversConfig())
    np.testing.assert_allclose(out, [0.3, 0.4], atol=1e-9)


def test_only_object_sized_pieces_away_from_the_sensor_can_move():
    cfg = MoversConfig()
    rng = np.random.default_rng(2)
    person = np.c_[rng.uniform(9.8, 10.2, 100), rng.uniform(-0.2, 0.2, 100), rng.uniform(0, 1.7, 100)]
    assert _plausible(person, np.array([10.0, 0.0, 0.85, 1.0, 0.8, 1.7, 0.0]), cfg)
    # One face 4 m long may be a car's side (its motion is judged once known, see _face_moves);
    # one 8 m long is a wall.
    side = np.c_[rng.uniform(5, 9, 100), np.full(100, 3.0), rng.uniform(0, 2, 100)]
    assert _plausible(side, np.array([7.0, 3.0, 1.0, 4.2, 0.8, 2.0, 0.0]), cfg)
    wall = np.c_[rng.uniform(1, 9, 200), np.full(200, 3.0), rng.uniform(0, 2, 200)]
    assert not _plausible(wall, np.array([5.0, 3.0, 1.0, 8.2, 0.8, 2.0, 0.0]), cfg)
    assert not _plausible(person - [9.0, 0.0, 0.0], np.array([1.0, 0.0, 0.85, 1.0, 0.8, 1.7, 0.0]), cfg)
    assert not _plausible(person, np.array([10.0, 0.0, 2.0, 12.0, 3.0, 4.0, 0.0]), cfg)


def test_a_small_box_with_a_motion_it_cannot_make_is_refitted_or_dropped():
    rng = np.random.default_rng(3)
    cfg = MoversConfig()
    # A person-sized corner that walks 0.15 m in x between the scans.
    src = np.vstack([_plane_points(rng, (10.0, 0.0, 0.8), (-1.0, 0.0, 0.0), 0.5, 150),
                     _plane_points(rng, (10.25, -0.25, 0.8), (0.0, -1.0, 0.0), 0.5, 150)])
    normals = np.vstack([np.tile([-1.0, 0.0, 0.0], (150, 1)), np.tile([0.0, -1.0, 0.0], (150, 1))])
    tgt = src + [0.15, 0.0, 0.0]
    box = np.array([10.1, -0.1, 0.8, 0.6, 0.6, 1.6, 0.0])
    action, motion = _refit(src, box, np.array([0.0, 2.0, 1.5]), np.eye(4), NNIndex(tgt), normals, cfg,
                            np.random.default_rng(0))
    assert action == "move" and abs(motion[1] - 0.15) < 0.02
    # Its target gone (nothing to match within reach): its impossible motion is dropped.
    far = NNIndex(tgt + [0.0, 30.0, 0.0])
    assert _refit(src, box, np.array([0.0, 2.0, 1.5]), np.eye(4), far, normals, cfg,
                  np.random.default_rng(0))[0] == "drop"


def test_a_short_face_with_free_ends_shows_its_motion_along_it():
    rng = np.random.default_rng(4)
    cfg = MoversConfig()
    face = _plane_points(rng, (10.0, 0.0, 0.8), (1.0, 0.0, 0.0), size=1.0, n=300)  # a cyclist side-on
    index, normals = NNIndex(face), np.tile([1.0, 0.0, 0.0], (len(face), 1))
    shift = np.array([0.0, 0.3])
    np.testing.assert_allclose(_observed_shift(face, index, normals, shift, cfg), [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(_observed_shift(face, index, normals, shift, cfg, free_ends=lambda u: True),
                               [0.0, 0.3], atol=1e-9)
    np.testing.assert_allclose(_observed_shift(face, index, normals, shift, cfg, free_ends=lambda u: False),
                               [0.0, 0.0], atol=1e-9)
    # A step below min_motion along the unobserved direction stays unobserved.
    tiny = np.array([0.0, 0.5 * cfg.min_motion])
    np.testing.assert_allclose(_observed_shift(face, index, normals, tiny, cfg, free_ends=lambda u: True),
                               [0.0, 0.0], atol=1e-9)


def test_views_tell_an_objects_own_outline_from_an_occlusion_boundary():
    rng = np.random.default_rng(5)
    cfg = MoversConfig()
    obj = _plane_points(rng, (10.0, 0.0, 0.8), (1.0, 0.0, 0.0), size=1.0, n=300)  # y in [-0.5, 0.5]
    background = np.c_[np.full(2000, 25.0), rng.uniform(-6, 6, 2000), rng.uniform(-1, 3, 2000)]
    u = np.array([0.0, 1.0])
    free = _Views(np.vstack([obj, background]), np.vstack([obj, background]), np.zeros(3), cfg)
    assert free.ends_free(obj, obj, u)
    # A post 4 m in front of the object, on the rays just past its +y end: that end is an occlusion.
    post = np.c_[np.full(400, 6.0), rng.uniform(0.31, 0.6, 400), rng.uniform(-0.5, 2.0, 400)]
    cut = _Views(np.vstack([obj, post, background]), np.vstack([obj, post, background]), np.zeros(3), cfg)
    assert not cut.ends_free(obj, obj, u)
    # Longer than the limit along u: not counted; a car's length passes the movers' own limit.
    car = np.c_[np.full(400, 10.0), rng.uniform(-2.0, 2.0, 400), rng.uniform(0.2, 1.5, 400)]
    cars = _Views(np.vstack([car, background]), np.vstack([car, background]), np.zeros(3), cfg)
    assert not cars.ends_free(car, car, u)  # max_face_length (2.5 m) by default
    assert cars.ends_free(car, car, u, max_length=cfg.end_length)


def test_views_measure_how_much_of_an_objects_old_place_the_target_hides():
    rng = np.random.default_rng(6)
    cfg = MoversConfig()
    pole = np.c_[rng.uniform(14.9, 15.1, 200), rng.uniform(-0.1, 0.1, 200), rng.uniform(0, 2, 200)]
    van = np.c_[np.full(3000, 8.0), rng.uniform(-2, 2, 3000), rng.uniform(-0.5, 2.5, 3000)]
    open_view = _Views(pole, pole, np.zeros(3), cfg)
    assert open_view.hidden_share(pole, 0.2) == 0.0
    hidden = _Views(pole, np.vstack([van, pole[:0]]), np.zeros(3), cfg)
    assert hidden.hidden_share(pole, 0.2) > 0.9
    # The object's own new place a motion's length nearer does not count as hiding it.
    assert _Views(pole, pole - [1.0, 0.0, 0.0], np.zeros(3), cfg).hidden_share(pole, 1.0) == 0.0


def _exact_pieces(pts, eps):
    """Connected pieces of rows closer than ``eps``, every pair compared (the oracle)."""
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial.distance import cdist

    return connected_components(cdist(pts, pts) < eps, directed=False)[1]


def test_object_rows_hold_every_row_the_exact_pieces_join():
    rng = np.random.default_rng(7)
    cfg = MoversConfig()
    # A dense car-sized block, a second block 0.5 m away (joins), a third 1.5 m away (does not),
    # and the ground under them.
    blocks = [rng.uniform([8, -1, 0.2], [12, 1, 1.5], (900, 3)), rng.uniform([12.5, -1, 0.2], [13.5, 1, 1.5], (200, 3)),
              rng.uniform([15, -1, 0.2], [16, 1, 1.5], (200, 3))]
    ground = np.c_[rng.uniform(5, 20, (800, 2)) * [1, 0.3], np.zeros(800)]
    pts = np.vstack(blocks + [ground])
    is_ground = np.r_[np.zeros(1300, bool), np.ones(800, bool)]
    movable = np.flatnonzero(~is_ground)
    from sfl_core.ops.boxes import PointTree

    rect = np.array([10.0, 0.0, 0.85, 4.0, 2.0, 1.3, 0.0])
    far = np.array([15.5, 0.0, 0.85, 1.0, 2.0, 1.3, 0.0])  # queried together, each its own pieces
    cores = [movable[points_in_boxes(pts[movable], r[None]) == 0] for r in (rect, far)]
    got, got_far = _object_rows(pts, movable, PointTree(pts[movable]), _GroundHeight(pts, is_ground),
                                [rect, far], cores, cfg)
    assert set(got_far) == set(range(1100, 1300))
    labels = _exact_pieces(pts[movable], cfg.segment_eps)
    inside = np.abs(pts[movable, 0] - 10.0) < 2.0
    want = movable[np.isin(labels, np.unique(labels[inside]))]
    assert set(want) <= set(got)  # pieces only grow
    assert set(got) <= set(range(1100))  # the far block stays apart
    assert 900 <= len(got) <= 1100


def test_slide_puts_a_side_on_object_where_its_ends_fit():
    from sfl_core.labeller.distance import plane_residual
    from sfl_core.ops.planar_icp import apply_planar_motion

    rng = np.random.default_rng(8)
    cfg = MoversConfig()
    # A car's side seen side-on (a face across y), 4 m long, moved 0.9 m along itself; the target
    # samples it elsewhere along the face, as a spinning lidar does.
    src = np.c_[rng.uniform(0.0, 4.0, 3000), np.full(3000, 5.0), rng.uniform(0.0, 1.5, 3000)]
    tgt = np.c_[rng.uniform(0.9, 4.9, 3000), np.full(3000, 5.0), rng.uniform(0.0, 1.5, 3000)]
    index, normals = NNIndex(tgt), np.tile([0.0, -1.0, 0.0], (3000, 1))
    box = np.array([2.0, 5.0, 0.75, 4.0, 0.3, 1.5, 0.0])
    centre = box[:3]
    sub = src[:300]

    def cost(m):
        return float(plane_residual(apply_planar_motion(sub, centre, m), index, normals, mix=0.01,
                                    tau=cfg.tau, slack=cfg.slack).mean())

    start = np.array([0.0, 0.75, 0.0])  # inside the band the slack leaves flat
    assert abs(cost(start) - cost(np.array([0.0, 0.9, 0.0]))) < 0.01
    from sfl_core.labeller.movers import _end_rows

    best, c = _slide(start, cost(start), cost, _end_rows(src, box, cfg), np.eye(4), centre, box, 2.5, index,
                     normals, cfg)
    assert abs(best[1] - 0.9) <= 0.05 and abs(best[2]) < 1e-9 and c <= cost(start) + cfg.slide_tolerance
    # Never farther than slide_reach from where the registration put it.
    far = np.array([0.0, -0.6, 0.0])
    best, _ = _slide(far, cost(far), cost, _end_rows(src, box, cfg), np.eye(4), centre, box, 2.5, index, normals, cfg)
    assert abs(best[1] - far[1]) <= cfg.slide_reach + 1e-9


def _blob(rng, centre, n, size=(0.5, 0.5, 1.7)):
    """``n`` points inside a box of ``size`` standing at ``centre`` (x, y, ground z)."""
    lo = np.array([centre[0] - size[0] / 2, centre[1] - size[1] / 2, centre[2]])
    return lo + rng.uniform(0, 1, (n, 3)) * np.asarray(size)


def _ground_grid(extent=30.0, step=0.5, z=0.0):
    g = np.arange(-extent, extent + 1e-9, step)
    xx, yy = np.meshgrid(g, g)
    return np.c_[xx.ravel(), yy.ravel(), np.full(xx.size, z)]


def test_dense_candidates_find_a_pedestrian_the_sample_never_saw():
    rng = np.random.default_rng(8)
    cfg = MoversConfig()
    ground = _ground_grid()
    wall = np.c_[rng.uniform(-10, 10, 3000), np.full(3000, -15.0), rng.uniform(0, 3, 3000)]
    person = _blob(rng, (4.0, 18.0, 0.0), 20)
    pts1 = np.vstack([ground, wall, person]).astype(np.float32)
    is_ground = np.r_[np.ones(len(ground), bool), np.zeros(len(wall) + len(person), bool)]
    free = ~is_ground
    gh = _GroundHeight(pts1, is_ground)
    target_still = np.vstack([wall, person]).astype(np.float32)
    target_moved = np.vstack([wall, person + [0.15, 0.0, 0.0]]).astype(np.float32)
    person_rows = np.arange(len(pts1) - len(person), len(pts1))
    found = _dense_candidates(pts1, free, gh, target_moved, np.eye(4), [], cfg, (0.0, 0.0, 0.0))
    assert any(np.isin(person_rows, g).mean() > 0.5 for g in found)
    assert not any(np.isin(g, person_rows).mean() < 0.5 for g in found)  # the still wall is no candidate
    # Nothing moved: no candidate at all; a piece a sample candidate holds is not offered twice.
    assert _dense_candidates(pts1, free, gh, target_still, np.eye(4), [], cfg, (0.0, 0.0, 0.0)) == []
    held_rect = fit_rectangle(pts1[person_rows[:3]], pad=0.3)
    held = _dense_candidates(pts1, free, gh, target_moved, np.eye(4), [held_rect], cfg, (0.0, 0.0, 0.0))
    assert not any(np.isin(person_rows, g).any() for g in held)
    off = dataclasses.replace(cfg, dense_min_rows=100)
    assert _dense_candidates(pts1, free, gh, target_moved, np.eye(4), [], off, (0.0, 0.0, 0.0)) == []


def test_point_shift_registers_a_few_rows_without_normals():
    rng = np.random.default_rng(9)
    src = _blob(rng, (20.0, 3.0, 0.0), 20)
    step = np.array([0.14, -0.06, 0.0])
    tgt = src + step + rng.normal(0, 0.005, src.shape)
    clutter = _blob(rng, (23.0, 3.0, 0.0), 200, size=(1.0, 1.0, 2.0))  # farther than the stages reach
    shift = _point_shift(src, NNIndex(np.vstack([tgt, clutter])), np.zeros(2))
    np.testing.assert_allclose(shift, step[:2], atol=0.02)


def test_batched_shift_icp_damps_a_direction_the_normals_do_not_see():
    # A face across x, sampled anew in the target 0.1 m on, whose normals are a little noisy in y:
    # nothing observes y, and an undamped step there follows the noise.
    undamped = []
    for seed in (12, 13, 14):
        rng = np.random.default_rng(seed)
        face = _plane_points(rng, (10.0, 0.0, 0.8), (1.0, 0.0, 0.0), size=1.0, n=40)
        tgt = _plane_points(rng, (10.1, 0.0, 0.8), (1.0, 0.0, 0.0), size=1.0, n=40)
        normals = np.tile([1.0, 0.0, 0.0], (len(tgt), 1))
        normals[:, 1] += rng.normal(0, 0.05, len(tgt))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        group, start, index = np.zeros(len(face), np.int64), np.zeros((1, 2)), NNIndex(tgt)
        shift = _batched_shift_icp(face, group, start, index, normals)
        assert abs(shift[0, 0] - 0.1) < 0.01 and abs(shift[0, 1]) < 0.02
        undamped.append(abs(_batched_shift_icp(face, group, start, index, normals, damping=0.0)[0, 1]))
    assert max(undamped) > 0.05


def test_a_small_objects_motion_is_its_whole_registered_step():
    rng = np.random.default_rng(11)
    cfg = MoversConfig()
    # A person-sized corner: a face across x (150 rows) and a narrow strip across y (12 rows),
    # too few for the y direction to count as observed, enough to register it.
    src = np.vstack([_plane_points(rng, (10.0, 0.0, 0.8), (-1.0, 0.0, 0.0), 0.5, 150),
                     _plane_points(rng, (10.2, -0.25, 0.8), (0.0, -1.0, 0.0), 0.4, 12)])
    normals = np.vstack([np.tile([-1.0, 0.0, 0.0], (150, 1)), np.tile([0.0, -1.0, 0.0], (12, 1))])
    step = np.array([0.12, 0.08, 0.0])
    box = np.array([10.1, -0.1, 0.8, 0.7, 0.7, 1.6, 0.0])
    fit = _register(src, box, np.eye(4), NNIndex(src + step), normals, np.zeros(2), None, cfg,
                    np.random.default_rng(0))
    assert fit is not None and fit.passes(cfg)
    assert abs(fit.observed[1]) < 0.02  # y is not observed ...
    np.testing.assert_allclose(fit.motion[1:], step[:2], atol=0.02)  # ... yet the motion keeps it


def test_moving_part_keeps_the_rows_that_move_and_leaves_what_stands_beside_them():
    rng = np.random.default_rng(12)
    cfg = MoversConfig()
    # A slow car's corner (two faces) creeping 0.14 m in -y, a bush a few decimetres from it.
    corner = np.vstack([_plane_points(rng, (5.0, 7.3, 0.7), (0.0, -1.0, 0.0), 1.0, 200),
                        _plane_points(rng, (4.5, 7.8, 0.7), (-1.0, 0.0, 0.0), 1.0, 200)])
    bush = _blob(rng, (4.1, 6.8, 0.0), 150, size=(0.5, 0.5, 0.7))
    pts1 = np.vstack([corner, bush])
    step = np.array([0.0, -0.14, 0.0])
    target = np.vstack([corner + step, bush])
    from sfl_core.preprocess.normals import estimate_normals

    normals = estimate_normals(target.astype(np.float32), knn=12).astype(np.float64)
    rows = np.arange(len(pts1))
    part = _moving_part(pts1, rows, np.eye(4), NNIndex(target), normals, step[:2], cfg)
    face = rows < 200  # the face across the motion shows it; the other slides along itself
    car = rows < len(corner)
    assert np.isin(rows[face], part).mean() > 0.95 and np.isin(rows[car], part).mean() > 0.6
    assert np.isin(rows[~car], part).mean() < 0.2
    # A shift that moves nothing better than the ego motion leaves no part.
    assert len(_moving_part(pts1, rows, np.eye(4), NNIndex(pts1), normals, np.zeros(2), cfg)) == 0


def test_a_piece_beside_a_moving_box_joins_it_when_the_box_motion_fits_it():
    rng = np.random.default_rng(13)
    cfg = MoversConfig()
    # A far car's lower body is boxed and drives 0.8 m in x; its roof, left out, is a candidate.
    body = np.vstack([_plane_points(rng, (28.0, 0.0, 0.5), (-1.0, 0.0, 0.0), 1.0, 120),
                      _plane_points(rng, (29.5, -1.0, 0.5), (0.0, -1.0, 0.0), 1.0, 120)])
    roof = _plane_points(rng, (29.0, 0.0, 1.2), (-0.5, 0.0, 1.0), 0.8, 40)
    post = _blob(rng, (26.0, 3.0, 0.0), 40, size=(0.2, 0.2, 2.0))  # stands still, also a candidate
    step = np.array([0.8, 0.0, 0.0])
    target = np.vstack([body + step, roof + step, post])
    from sfl_core.preprocess.normals import estimate_normals

    normals = estimate_normals(target.astype(np.float32), knn=12).astype(np.float64)
    pts1 = np.vstack([body, roof, post])
    roof_rows = np.arange(len(body), len(body) + len(roof))
    post_rows = np.arange(len(body) + len(roof), len(pts1))
    box = np.array([28.8, -0.3, 0.5, 2.0, 1.6, 1.0, 0.0])
    moving = (box[None], np.array([[0.0, 0.8, 0.0]]))
    joins = _join_moving(pts1, [roof_rows, post_rows], moving, np.eye(4), NNIndex(target), normals, cfg)
    assert len(joins) == 1 and joins[0][0] == 0 and np.array_equal(joins[0][1], roof_rows)
    # The same roof beside a box that does not move the way it does stays a candidate of its own.
    still = (box[None], np.array([[0.0, 0.0, 0.8]]))
    assert _join_moving(pts1, [roof_rows], still, np.eye(4), NNIndex(target), normals, cfg) == []


def test_a_few_rows_sampled_one_column_on_are_not_a_mover_but_a_walker_is():
    cfg = MoversConfig()
    # A post at 21 m seen as 4 columns 0.15 m apart (along y) of 12 rings 0.1 m apart; the second
    # scan samples it 8 cm further round. Point to point, a step of a column offset fits it.
    y, z = np.meshgrid(np.arange(4) * 0.15, np.arange(12) * 0.1)
    post = np.c_[np.full(y.size, 21.0), y.ravel(), z.ravel()]
    box = np.array([21.0, 0.22, 0.55, 1.0, 0.8, 1.3, 0.0])
    normals = np.tile([-1.0, 0.0, 0.0], (len(post), 1))
    resampled = post + [0.0, 0.08, 0.0]
    fit = _register(post, box, np.eye(4), NNIndex(resampled), normals, np.zeros(2), None, cfg,
                    np.random.default_rng(0))
    assert fit is not None and abs(fit.observed[1]) >= cfg.min_motion  # the registration takes the bait ...
    assert fit.min_step > 0.1 and not fit.passes(cfg)  # ... the verdict does not
    walked = post + [0.0, 0.18, 0.0]
    fit = _register(post, box, np.eye(4), NNIndex(walked), normals, np.zeros(2), None, cfg, np.random.default_rng(0))
    assert fit.passes(cfg) and abs(fit.motion[2] - 0.18) < 0.02


def test_a_long_face_sliding_along_itself_is_no_mover_but_a_car_side_with_free_ends_is():
    rng = np.random.default_rng(14)
    cfg = MoversConfig()
    background = np.c_[np.full(3000, 30.0), rng.uniform(-15, 15, 3000), rng.uniform(-1, 3, 3000)]
    fence = np.c_[rng.uniform(-4, 5, 900), np.full(900, -8.5), rng.uniform(-1.5, 0.3, 900)]  # 9 m, y = -8.5
    views = _Views(np.vstack([fence, background]), np.vstack([fence, background]), np.zeros(3), cfg)
    box = np.array([0.5, -8.5, -0.6, 9.0, 0.3, 1.9, 0.0])
    assert not _face_moves(fence, box, np.array([0.0, 2.7, 0.0]), np.eye(4), views, cfg)  # along itself
    assert _face_moves(fence, box, np.array([0.0, 0.0, 0.3]), np.eye(4), views, cfg)  # across itself
    # ... a kept box's; a face the movers pass finds moving across itself is the scan pattern.
    assert not _face_moves(fence, box, np.array([0.0, 0.0, 0.3]), np.eye(4), views, cfg, across=False)
    # A car's side, 4.5 m, its ends its own outline: its motion along itself shows at its ends.
    side = np.c_[rng.uniform(2, 6.5, 600), np.full(600, -6.0), rng.uniform(-1.2, 0.2, 600)]
    moved = side + [0.8, 0.0, 0.0]
    car_views = _Views(np.vstack([side, background]), np.vstack([moved, background]), np.zeros(3), cfg)
    car = np.array([4.25, -6.0, -0.5, 4.6, 0.3, 1.5, 0.0])
    assert _face_moves(side, car, np.array([0.0, 0.8, 0.0]), np.eye(4), car_views, cfg)
    # A short piece is no face to judge.
    assert _face_moves(side[:50] * [0.3, 1, 1], car, np.array([0.0, 0.8, 0.0]), np.eye(4), car_views, cfg)
    # Found by the movers pass, the car has left the stretch behind it; a face that is still where
    # it was (a facade piece slid one gap along) has not, and one that runs out of the target's
    # crop cannot show its ends.
    drove, stood = NNIndex(np.vstack([moved, background])), NNIndex(np.vstack([side, background]))
    u = np.array([1.0, 0.0])
    assert _left_behind(side, u, np.array([0.8, 0.0]), drove) < 0.05
    assert _left_behind(side, u, np.array([0.8, 0.0]), stood) > 0.95
    crop = (np.array([-35.0, -35.0]), np.array([35.0, 35.0]))
    found = dict(across=False, extent=crop)
    assert _face_moves(side, car, np.array([0.0, 0.8, 0.0]), np.eye(4), car_views, cfg, target=drove, **found)
    assert not _face_moves(side, car, np.array([0.0, 0.8, 0.0]), np.eye(4), car_views, cfg, target=stood, **found)
    found["extent"] = (np.array([-7.0, -7.0]), np.array([7.0, 7.0]))  # the moved side reaches x = 7.3
    assert not _face_moves(side, car, np.array([0.0, 0.8, 0.0]), np.eye(4), car_views, cfg, target=drove, **found)
