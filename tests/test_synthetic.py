"""Synthetic LiDAR scenes: scans against the analytic surfaces, flow, masks, occlusion, presets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sfl_core.frames import apply_transform
from sfl_core.synthetic import SCENE_PRESETS, LidarModel, SceneConfig, SyntheticPair, simulate_pair
from sfl_core.synthetic.lidar import (
    KIND_BOX, KIND_CYLINDER, KIND_GROUND, KIND_NONE, Surfaces, box_signed_distance, cast_rays, ray_box, ray_cylinder, ray_plane,
)
from sfl_core.synthetic.scene import CLASS_CAR, CLASS_PEDESTRIAN, CLASS_TRUCK, draw_scene

TINY = SCENE_PRESETS["tiny"]
SIGMA = TINY.lidar.range_noise_std
TINY_SEEDS = (0, 1, 2)


def noise_free(config: SceneConfig) -> SceneConfig:
    return dataclasses.replace(config, lidar=dataclasses.replace(config.lidar, range_noise_std=0.0))


@pytest.fixture(scope="module")
def tiny_pairs() -> dict[int, SyntheticPair]:
    return {seed: simulate_pair("tiny", seed=seed) for seed in TINY_SEEDS}


@pytest.fixture(scope="module")
def benchmark_pair() -> SyntheticPair:
    return simulate_pair("benchmark", seed=3)


@pytest.fixture(scope="module")
def clean_pair() -> SyntheticPair:
    return simulate_pair(noise_free(TINY), seed=4)


def all_pairs(tiny_pairs, benchmark_pair):
    return [*tiny_pairs.values(), benchmark_pair]


def assert_within_noise(dist: np.ndarray, sigma: float, what: str) -> None:
    """Distances from noisy points to their surface: all within 5 sigma, 99.5% within 3 sigma."""
    assert dist.size > 0
    assert dist.max() <= 5 * sigma, f"{what}: max distance {dist.max():.4f} m over 5 sigma"
    assert np.mean(dist <= 3 * sigma) >= 0.995, f"{what}: only {np.mean(dist <= 3 * sigma):.4f} within 3 sigma"


def test_scans_lie_on_their_surfaces(tiny_pairs, benchmark_pair):
    for sim in all_pairs(tiny_pairs, benchmark_pair):
        sigma = sim.config.lidar.range_noise_std
        assert_within_noise(sim.surface_distance(sim.pair.pc1, time=1), sigma, f"{sim.pair.name} pc1")
        assert_within_noise(sim.surface_distance(sim.pair.pc2, time=2), sigma, f"{sim.pair.name} pc2")


def test_noise_free_hits_are_exactly_on_the_surfaces(clean_pair):
    assert clean_pair.surface_distance(clean_pair.pair.pc1, time=1).max() < 1e-4
    assert clean_pair.surface_distance(clean_pair.pair.pc2, time=2).max() < 1e-4


def test_flow_moves_scan1_onto_scan2_surfaces(tiny_pairs, benchmark_pair):
    for sim in all_pairs(tiny_pairs, benchmark_pair):
        sigma = sim.config.lidar.range_noise_std
        warped = sim.pair.pc1 + sim.pair.flow
        assert_within_noise(sim.surface_distance(warped, time=2), sigma, f"{sim.pair.name} pc1 + flow")


def test_the_surface_check_fails_without_the_right_flow(tiny_pairs, benchmark_pair):
    tol = 4 * SIGMA
    for sim in all_pairs(tiny_pairs, benchmark_pair):
        pair = sim.pair
        zero = sim.surface_distance(pair.pc1, time=2) > tol
        assert zero.mean() > 0.10, f"{pair.name}: zero flow leaves only {zero.mean():.3f} of points off the surfaces"
        assert zero[~pair.ground1].mean() > 0.25
        assert zero[pair.dynamic].mean() > 0.2
        ego_only = sim.surface_distance(apply_transform(pair.ego_T, pair.pc1), time=2) > tol
        assert not ego_only[~pair.dynamic].any(), "ego motion alone must explain every static point"
        assert ego_only[pair.dynamic].mean() > 0.1, "ego motion alone must not explain the movers"


def test_object_points_keep_their_box_local_coordinates(tiny_pairs, benchmark_pair):
    # A stronger form of rigidity: each object point has the same box-local coordinates before and
    # after its flow, while ego-only flow shifts them for every mover.
    for sim in all_pairs(tiny_pairs, benchmark_pair):
        pair = sim.pair
        for k in sim.instance_ids:
            rows = pair.instances == k
            if rows.sum() < 5:
                continue
            q1 = apply_transform(np.linalg.inv(box_pose(sim.boxes1[k])), pair.pc1[rows].astype(np.float64))
            q2 = apply_transform(np.linalg.inv(box_pose(sim.boxes2[k])), (pair.pc1 + pair.flow)[rows].astype(np.float64))
            np.testing.assert_allclose(q2, q1, atol=1e-4)
            if sim.moving[k]:
                q_ego = apply_transform(np.linalg.inv(box_pose(sim.boxes2[k])), apply_transform(pair.ego_T, pair.pc1[rows]))
                assert np.abs(q_ego - q1).max() > 0.05


def box_pose(box: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(box[6]), np.sin(box[6])
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = box[:3]
    return T


def test_same_seed_same_pair_different_seed_different_scene():
    a, b, c = simulate_pair("tiny", seed=7), simulate_pair("tiny", seed=7), simulate_pair("tiny", seed=8)
    pair_fields = ("pc1", "pc2", "flow", "ground1", "ground2", "dynamic", "classes", "instances", "intensity1", "intensity2")
    for name in (*pair_fields, "ego_T"):
        np.testing.assert_array_equal(getattr(a.pair, name), getattr(b.pair, name), err_msg=name)
    for name in ("boxes1", "boxes2", "box_T", "pose1", "pose2", "ring1", "column1"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.pair.name == "synthetic-tiny-seed7"
    assert a.boxes1.shape != c.boxes1.shape or not np.allclose(a.boxes1, c.boxes1)
    assert not np.allclose(a.pair.ego_T, c.pair.ego_T)


def test_points_sit_on_the_beams_and_columns(tiny_pairs, benchmark_pair):
    for sim in all_pairs(tiny_pairs, benchmark_pair):
        lidar, pc1 = sim.config.lidar, sim.pair.pc1.astype(np.float64)
        beams = lidar.elevations()
        elevation = np.arctan2(pc1[:, 2], np.hypot(pc1[:, 0], pc1[:, 1]))
        nearest = np.abs(elevation[:, None] - beams[None, :]).argmin(axis=1)
        np.testing.assert_array_equal(nearest, sim.ring1)
        assert np.abs(elevation - beams[sim.ring1]).max() < 1e-5
        azimuth = np.arctan2(pc1[:, 1], pc1[:, 0])
        step = 2 * np.pi / lidar.n_columns
        off = np.angle(np.exp(1j * (azimuth - sim.column1 * step)))
        assert np.abs(off).max() < 1e-5
        assert len(np.unique(np.round(elevation, 4))) <= lidar.beams


def test_ground_returns_lie_on_the_beam_cones(tiny_pairs):
    # The ground range of each (ring, column) ray, solved here from the plane, matches the point's range.
    for sim in tiny_pairs.values():
        pair = sim.pair
        plane = sim.layout.surfaces(1).plane
        dirs = sim.config.lidar.ray_directions()[sim.ring1[pair.ground1], sim.column1[pair.ground1]]
        t_plane = plane[3] / (dirs @ plane[:3])
        rng = np.linalg.norm(pair.pc1[pair.ground1].astype(np.float64), axis=1)
        assert np.abs(rng - t_plane).max() <= 5 * SIGMA
        assert np.all(dirs[:, 2] < 0)


def sphere_trace(surfaces: Surfaces, dirs: np.ndarray, t_max: float, iters: int = 3000, eps: float = 1e-6):
    """Independent oracle: march each origin ray by the distance to the nearest surface until it touches one."""
    t = np.zeros(len(dirs))
    hit = np.zeros(len(dirs), dtype=bool)
    active = np.ones(len(dirs), dtype=bool)
    for _ in range(iters):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        d = surfaces.distance(dirs[idx] * t[idx, None])
        t[idx] += d
        touched = d < eps
        hit[idx[touched]] = True
        active[idx[touched | (t[idx] > t_max)]] = False
    assert not active.any(), "sphere tracing did not settle"
    return t, hit


def test_nearest_hit_wins_against_a_sphere_tracing_oracle(clean_pair):
    sim, lidar = clean_pair, clean_pair.config.lidar
    pair = sim.pair
    assert len(set(zip(sim.ring1.tolist(), sim.column1.tolist()))) == pair.pc1.shape[0], "one point per ray at most"
    rng = np.random.default_rng(0)
    dirs_all = lidar.ray_directions().reshape(-1, 3)
    returned = np.zeros(dirs_all.shape[0], dtype=bool)
    returned[sim.ring1 * lidar.n_columns + sim.column1] = True
    rows = rng.choice(np.flatnonzero(returned), 600, replace=False)
    object_rows = np.flatnonzero(pair.instances >= 0)
    rows = np.concatenate([rows, (sim.ring1 * lidar.n_columns + sim.column1)[rng.choice(object_rows, 200)]])
    misses = rng.choice(np.flatnonzero(~returned), 200, replace=False)
    surfaces = sim.layout.surfaces(1)

    t, hit = sphere_trace(surfaces, dirs_all[rows], lidar.max_range + 1.0)
    ranges = np.zeros(dirs_all.shape[0])
    ranges[sim.ring1 * lidar.n_columns + sim.column1] = np.linalg.norm(pair.pc1.astype(np.float64), axis=1)
    assert hit.all()
    np.testing.assert_allclose(t, ranges[rows], atol=2e-3)

    t_miss, hit_miss = sphere_trace(surfaces, dirs_all[misses], lidar.max_range + 1.0)
    assert np.all(~hit_miss | (t_miss > lidar.max_range - 1e-3) | (t_miss < lidar.min_range))


@pytest.mark.parametrize("preset", ["tiny", "default"])
def test_windowed_ray_cast_equals_brute_force(preset):
    # The reference tests every ray against every shape; the real cast only tests each shape's window.
    config = SCENE_PRESETS[preset]
    lay = draw_scene(config, seed=5)
    for time in (1, 2):
        surfaces = lay.surfaces(time)
        dirs = config.lidar.ray_directions()
        candidates = [ray_plane(dirs, surfaces.plane)]
        candidates += [ray_box(dirs, box) for box in surfaces.boxes]
        candidates += [ray_cylinder(dirs, cyl) for cyl in surfaces.cylinders]
        candidates = np.stack(candidates)
        cast = cast_rays(config.lidar, surfaces)
        np.testing.assert_array_equal(cast.t, candidates.min(axis=0))
        first = candidates.argmin(axis=0)
        hit = np.isfinite(cast.t)
        n_box = surfaces.boxes.shape[0]
        expected_kind = np.where(first == 0, KIND_GROUND, np.where(first <= n_box, KIND_BOX, KIND_CYLINDER))
        np.testing.assert_array_equal(cast.kind[hit], expected_kind[hit])
        np.testing.assert_array_equal(cast.kind[~hit], KIND_NONE)


def test_a_box_in_front_hides_what_is_behind_it():
    lidar = LidarModel(beams=8, elevation_max_deg=5.0, elevation_min_deg=-5.0, azimuth_resolution_deg=1.0,
                       min_range=0.5, max_range=100.0)
    plane = np.array([0.0, 0.0, 1.0, -1.73])
    near = [10.0, 0.0, 0.0, 2.0, 2.0, 4.0, 0.0]
    far = [20.0, 0.0, 0.0, 4.0, 10.0, 6.0, 0.0]
    pole = [30.0, 0.0, -3.0, 5.0, 0.5]
    cast = cast_rays(lidar, Surfaces(plane=plane, boxes=np.array([far, near]), cylinders=np.array([pole])))
    forward = cast.t[:, 0]  # column 0 looks along +x
    level = np.abs(lidar.elevations()) < np.deg2rad(4.0)
    assert np.all((cast.kind[level, 0] == KIND_BOX) & (cast.index[level, 0] == 1))
    expected = (10.0 - 1.0) / np.cos(lidar.elevations()[level])
    np.testing.assert_allclose(forward[level], expected, rtol=1e-9)
    # A column that clears the near box but not the wide far one sees the far box.
    col = int(round(np.rad2deg(np.arctan2(3.0, 18.0))))
    assert np.all((cast.kind[level, col] == KIND_BOX) & (cast.index[level, col] == 0))
    np.testing.assert_allclose(cast.t[level, col], 18.0 / np.cos(np.deg2rad(col)) / np.cos(lidar.elevations()[level]), rtol=1e-9)


def test_flow_structure(tiny_pairs, benchmark_pair):
    for sim in all_pairs(tiny_pairs, benchmark_pair):
        pair = sim.pair
        pc1 = pair.pc1.astype(np.float64)
        background = pair.instances < 0
        ego_flow = apply_transform(pair.ego_T, pc1) - pc1
        np.testing.assert_allclose(pair.flow[background], ego_flow[background], rtol=0, atol=2e-5)
        np.testing.assert_allclose(pair.ego_T, np.linalg.inv(sim.pose2) @ sim.pose1, atol=1e-12)
        np.testing.assert_array_equal(pair.dynamic, (pair.instances >= 0) & sim.moving[np.maximum(pair.instances, 0)])
        np.testing.assert_array_equal(pair.classes, np.where(background, -1, sim.object_classes[np.maximum(pair.instances, 0)]))
        for k in sim.instance_ids:
            rows = np.flatnonzero(pair.instances == k)
            if not sim.moving[k]:
                np.testing.assert_allclose(sim.box_T[k], pair.ego_T, atol=1e-9)
            if rows.size < 3:
                continue
            np.testing.assert_allclose(pair.flow[rows], apply_transform(sim.box_T[k], pc1[rows]) - pc1[rows], atol=2e-5)
            sample = rows[:: max(1, rows.size // 150)]
            p, q = pc1[sample], pc1[sample] + pair.flow[sample]
            d1 = np.linalg.norm(p[:, None] - p[None], axis=-1)
            d2 = np.linalg.norm(q[:, None] - q[None], axis=-1)
            np.testing.assert_allclose(d2, d1, atol=1e-4)
            # box_T carries box 1 onto box 2 (centre and heading).
            centre2 = apply_transform(sim.box_T[k], sim.boxes1[k][None, :3])[0]
            np.testing.assert_allclose(centre2, sim.boxes2[k, :3], atol=1e-9)
            heading = np.arctan2(sim.box_T[k][1, 0], sim.box_T[k][0, 0])
            assert abs(np.angle(np.exp(1j * (sim.boxes1[k, 6] + heading - sim.boxes2[k, 6])))) < 1e-9
            assert np.abs(box_signed_distance(pc1[rows], sim.boxes1[k])).max() <= 5 * SIGMA


def test_ground_masks_mark_exactly_the_ground_hits(clean_pair):
    sim = clean_pair
    for pts, ground, time in ((sim.pair.pc1, sim.pair.ground1, 1), (sim.pair.pc2, sim.pair.ground2, 2)):
        surfaces = sim.layout.surfaces(time)
        on_plane = surfaces.distance(pts, kinds=("ground",)) < 1e-4
        on_other = surfaces.distance(pts, kinds=("box", "cylinder")) < 1e-4
        assert ground.any() and (~ground).any()
        assert np.all(on_plane[ground])
        assert np.all(on_other[~ground])
        # Only where a solid meets the ground can a non-ground hit also touch the plane.
        assert np.mean(on_plane[~ground]) < 0.01
        assert np.mean(on_other[ground]) < 0.01


def test_pair_record(tiny_pairs):
    sim = tiny_pairs[0]
    pair = sim.pair
    assert pair.flow_kind == "gt" and pair.has_gt and pair.frame == "lidar"
    assert pair.timestamps == (0.0, 0.1)
    K = sim.boxes1.shape[0]
    assert sim.boxes1.shape == sim.boxes2.shape == (K, 7) and sim.box_T.shape == (K, 4, 4)
    np.testing.assert_array_equal(sim.instance_ids, np.arange(K))
    assert set(np.unique(pair.instances)) <= set(range(-1, K))
    for inten in (pair.intensity1, pair.intensity2):
        assert inten.dtype == np.float32 and inten.min() >= 0 and inten.max() <= 1
    # Painted lines and vehicles are brighter than asphalt on average.
    assert pair.intensity1[pair.ground1].mean() < pair.intensity1[pair.instances >= 0].mean()
    assert sim.classes2.shape == (pair.pc2.shape[0],) and (sim.instances2 >= 0).any()
    assert sim.pair.dynamic.any() and (pair.classes == CLASS_PEDESTRIAN).any() == (sim.object_classes == CLASS_PEDESTRIAN).any()


def test_every_preset_runs_and_is_consistent():
    for name in SCENE_PRESETS:
        sim = simulate_pair(name, seed=11)
        lidar = sim.config.lidar
        assert sim.pair.name == f"synthetic-{name}-seed11"
        assert 0.3 * lidar.beams * lidar.n_columns < sim.pair.pc1.shape[0] <= lidar.beams * lidar.n_columns
        assert sim.pair.ground1.mean() > 0.2 and (sim.pair.instances >= 0).any() and sim.pair.dynamic.any()
        assert np.abs(sim.pair.flow).max() < 3.0


def test_benchmark_preset_is_frozen():
    cfg = SCENE_PRESETS["benchmark"]
    assert cfg.lidar == LidarModel(beams=64, elevation_max_deg=2.0, elevation_min_deg=-24.8, azimuth_resolution_deg=0.18,
                                   min_range=1.0, max_range=80.0, range_noise_std=0.02, mount_height=1.73, dropout=0.0)
    assert cfg.lidar.n_columns == 2000
    motion = (cfg.dt, cfg.n_vehicles, cfg.n_moving, cfg.vehicle_speed, cfg.vehicle_yaw_rate)
    assert motion == (0.1, (6, 9), (3, 5), (3.0, 15.0), 0.3)
    assert (cfg.ego_speed, cfg.ego_yaw_rate, cfg.object_range, cfg.ground_slope) == ((5.0, 12.0), 0.2, 30.0, 0.03)


def footprint_samples(box: np.ndarray, step: float = 0.2) -> np.ndarray:
    """World xy (P,2) of a grid over a box footprint, edges included."""
    u = np.linspace(-0.5, 0.5, max(2, int(box[3] / step) + 1)) * box[3]
    v = np.linspace(-0.5, 0.5, max(2, int(box[4] / step) + 1)) * box[4]
    uu, vv = (a.ravel() for a in np.meshgrid(u, v))
    c, s = np.cos(box[6]), np.sin(box[6])
    return np.stack([box[0] + c * uu - s * vv, box[1] + s * uu + c * vv], axis=1)


def inside_footprint(xy: np.ndarray, box: np.ndarray) -> np.ndarray:
    c, s = np.cos(box[6]), np.sin(box[6])
    dx, dy = xy[:, 0] - box[0], xy[:, 1] - box[1]
    return (np.abs(c * dx + s * dy) < box[3] / 2) & (np.abs(-s * dx + c * dy) < box[4] / 2)


@pytest.mark.parametrize("seed", range(8))
def test_benchmark_scenes_meet_their_contract(seed):
    cfg = SCENE_PRESETS["benchmark"]
    lay = draw_scene("benchmark", seed=seed)
    vehicles = np.isin(lay.classes, (CLASS_CAR, CLASS_TRUCK))
    assert 6 <= vehicles.sum() <= 9
    movers = vehicles & lay.moving
    assert movers.sum() >= 3
    assert np.all((lay.speeds[movers] >= 3.0) & (lay.speeds[movers] <= 15.0))
    assert np.all(np.abs(lay.yaw_rates[vehicles]) <= 0.3)
    assert np.all(lay.speeds[vehicles & ~lay.moving] == 0)
    # The drawn motions are what the boxes and poses actually do over dt.
    chord = np.hypot(*(lay.boxes2[:, :2] - lay.boxes1[:, :2]).T) / cfg.dt
    np.testing.assert_allclose(chord, lay.speeds, rtol=1e-3)
    ego_speed = np.hypot(*(lay.pose2[:2, 3] - lay.pose1[:2, 3])) / cfg.dt
    assert 5.0 * 0.999 <= ego_speed <= 12.0 and abs(lay.ego_yaw_rate) <= 0.2
    ego_turn = np.arctan2(lay.pose2[1, 0], lay.pose2[0, 0]) - np.arctan2(lay.pose1[1, 0], lay.pose1[0, 0])
    assert abs(ego_turn - lay.ego_yaw_rate * cfg.dt) < 1e-9
    cars = lay.boxes1[lay.classes == CLASS_CAR]
    assert np.all((cars[:, 3] >= 3.8) & (cars[:, 3] <= 5.0) & (cars[:, 4] >= 1.6) & (cars[:, 4] <= 2.0))
    assert np.all((cars[:, 5] >= 1.4) & (cars[:, 5] <= 1.9))
    # Seen from the sensor, on the road, clear of each other, the ego car, the poles and the buildings.
    sensor_xy = lay.pose1[:2, 3]
    assert np.all(np.hypot(*(lay.boxes1[:, :2] - sensor_xy).T) <= cfg.object_range)
    assert lay.poles.shape[0] >= 4 and lay.buildings.shape[0] >= 4
    assert np.all(np.abs(lay.buildings[:, 1]) - lay.buildings[:, 4] / 2 > lay.curb[1])
    ego = [np.array([*pose[:2, 3], 0, 4.6, 1.9, 0, np.arctan2(pose[1, 0], pose[0, 0])]) for pose in (lay.pose1, lay.pose2)]
    for boxes, ego_box in zip((lay.boxes1, lay.boxes2), ego):
        for k, box in enumerate(boxes):
            xy = footprint_samples(box)
            if vehicles[k]:
                assert np.all(np.abs(xy[:, 1]) < lay.curb[1])
            for j, other in enumerate([*boxes, ego_box]):
                if j != k:
                    assert not inside_footprint(xy, other).any(), f"object {k} overlaps {j}"
            for cx, cy, _, _, r in lay.poles:
                assert np.all(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) > r)


def test_bad_input_is_refused_with_a_sentence(tiny_pairs):
    with pytest.raises(ValueError, match="unknown scene preset 'nope'.*tiny"):
        simulate_pair("nope")
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        simulate_pair("tiny", seed=-1)
    with pytest.raises(ValueError, match="LidarModel.beams"):
        LidarModel(beams=0)
    with pytest.raises(ValueError, match="min_range < max_range"):
        LidarModel(min_range=10.0, max_range=5.0)
    with pytest.raises(ValueError, match="n_moving"):
        SceneConfig(n_vehicles=(2, 2), n_moving=(3, 3))
    with pytest.raises(ValueError, match="vehicle_speed"):
        SceneConfig(vehicle_speed=(10.0, 3.0))
    with pytest.raises(ValueError, match=r"points must have shape \(P, 3\)"):
        tiny_pairs[0].surface_distance(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="time must be 1, 2 or 3"):
        tiny_pairs[0].surface_distance(np.zeros((4, 3)), time=4)
    crowded = dataclasses.replace(TINY, n_vehicles=(60, 60), n_moving=(0, 0), object_range=10.0)
    with pytest.raises(ValueError, match="could not place"):
        draw_scene(crowded, seed=0)


@pytest.mark.realdata
def test_benchmark_scans_resemble_a_real_hdl64_scan(shared_data, benchmark_pair):
    path = shared_data / "kitti-odometry-00" / "velodyne" / "000094.bin"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    real = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    syn = benchmark_pair.pair.pc1.astype(np.float64)
    assert 0.7 < syn.shape[0] / real.shape[0] < 1.3
    r_real, r_syn = np.linalg.norm(real, axis=1), np.linalg.norm(syn, axis=1)
    assert 0.5 < np.median(r_syn) / np.median(r_real) < 2.0
    assert abs(np.mean(r_syn < 20) - np.mean(r_real < 20)) < 0.15
    el_real = np.degrees(np.arctan2(real[:, 2], np.hypot(real[:, 0], real[:, 1])))
    el_syn = np.degrees(np.arctan2(syn[:, 2], np.hypot(syn[:, 0], syn[:, 1])))
    assert abs(np.percentile(el_real, 0.5) - np.percentile(el_syn, 0.5)) < 2.0
    # Ground sits about one mount height below the sensor in both.
    assert abs(np.percentile(real[:, 2], 5) - np.percentile(syn[:, 2], 5)) < 0.5


def test_dropout_removes_about_that_share_of_returns():
    lossy = dataclasses.replace(TINY, lidar=dataclasses.replace(TINY.lidar, dropout=0.3))
    full, dropped = simulate_pair(TINY, seed=2), simulate_pair(lossy, seed=2)
    share = dropped.pair.pc1.shape[0] / full.pair.pc1.shape[0]
    assert 0.65 < share < 0.75
    assert dropped.surface_distance(dropped.pair.pc1 + dropped.pair.flow, time=2).max() <= 5 * SIGMA


def test_config_types_are_checked():
    with pytest.raises(ValueError, match="LidarModel.range_noise_std must be a finite number"):
        LidarModel(range_noise_std="0.02")
    with pytest.raises(ValueError, match="SceneConfig.lanes"):
        SceneConfig(lanes=(0,))
    with pytest.raises(ValueError, match="SceneConfig.n_vehicles must hold integers"):
        SceneConfig(n_vehicles=(4.5, 8))
    assert SceneConfig(sidewalk_width=[2.0, 3.0]).sidewalk_width == (2.0, 3.0)


def test_spinning_lidars_see_a_moving_object_where_it_was_at_each_returns_moment():
    still, spun = simulate_pair("urban", seed=2), simulate_pair("urban-spin", seed=2)
    a, b = still.pair, spun.pair
    assert a.time1 is None and b.time1.dtype == np.float32 and b.time2.shape == (len(b.pc2),)
    assert 0.0 <= b.time1.min() and b.time1.max() < 0.1 and "spinning lidars" in b.notes[0]
    # Nothing but the moving objects changes: the sweep is ego-compensated.
    static = ~a.dynamic
    np.testing.assert_array_equal(a.pc1[static], b.pc1[static])
    # Each return's time is its azimuth's moment of the revolution, the lower 32 beams half a turn on.
    az = np.arctan2(b.pc1[static, 1].astype(np.float64), b.pc1[static, 0])
    phase = np.where(spun.ring1[static] < 32, 0.0, 0.5)
    want = np.mod((az + np.pi) / (2 * np.pi) + phase, 1.0) * 0.1
    near_wrap = np.minimum(want, 0.1 - want) < 1e-4
    np.testing.assert_allclose(b.time1[static][~near_wrap], want[~near_wrap], atol=2e-6)
    # A moving object's return is where its surface point was at the return's moment: the
    # instantaneous return moved along the object's own motion (from its two boxes, world frame)
    # for that share of the interval.
    lay, dt, tested = spun.layout, spun.config.dt, 0

    def pose(box):
        c, s_ = np.cos(box[6]), np.sin(box[6])
        T = np.eye(4)
        T[:3, :3] = [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]
        T[:3, 3] = box[:3]
        return T

    for k in np.flatnonzero(lay.moving):
        rows = a.instances == k
        if rows.sum() < 20:
            continue
        tested += 1
        motion = pose(lay.boxes2[k]) @ np.linalg.inv(pose(lay.boxes1[k]))
        world = apply_transform(lay.pose1, a.pc1[rows].astype(np.float64))
        want = world + (apply_transform(motion, world) - world) * (b.time1[rows, None] / dt)
        np.testing.assert_allclose(apply_transform(lay.pose1, b.pc1[rows].astype(np.float64)), want, atol=1e-4)
    assert tested >= 3
    with pytest.raises(ValueError, match="spin_phases"):
        dataclasses.replace(SCENE_PRESETS["urban-spin"], spin_phases=(0.0, 1.0))
