"""Tests of sfl_core.preprocess: crop, sampling, normals, ground, and the preprocess stage."""

from __future__ import annotations

from dataclasses import FrozenInstanceError
from pathlib import Path

import numpy as np
import pytest

from sfl_core.preprocess import (
    PREPROCESS_PRESETS,
    GroundParams,
    PreparedPair,
    PreprocessConfig,
    crop_mask,
    estimate_normals,
    ground_mask,
    preprocess,
    sample_indices,
)
from sfl_core.types import ScanPair

# A synthetic LiDAR scene, ray-cast in code: a road sloping up along +x, cars on it and a wall.
SENSOR_HEIGHT = 1.73


def ground_z(x, y, grade_x, grade_y):
    return -SENSOR_HEIGHT + grade_x * x + grade_y * y


def lidar_scene(seed=0, grade_x=0.03, grade_y=0.01, n_beams=32, n_azimuth=720, noise=0.01):
    """Return points (N,3) float32, is_ground (N,) bool, height above the road (N,), kind (N,) int.

    kind: 0 road, 1 car, 2 wall. Beams span -25..+2 degrees of elevation, max range 60 m.
    """
    rng = np.random.default_rng(seed)
    elev = np.radians(np.linspace(-25.0, 2.0, n_beams))
    azim = np.radians(np.arange(n_azimuth) * 360.0 / n_azimuth)
    e, a = np.meshgrid(elev, azim, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)

    # Ground plane z = z0 + gx x + gy y, hit at t = z0 / (dz - gx dx - gy dy).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = -SENSOR_HEIGHT / (d[:, 2] - grade_x * d[:, 0] - grade_y * d[:, 1])
    t_ground = np.where(t_ground > 0, t_ground, np.inf)

    # Axis-aligned boxes [xmin, xmax, ymin, ymax, bottom above road, top above road].
    cars = [(6, 10.5, -3.5, -1.7), (12, 16.5, 2.0, 3.8), (-14, -9.5, -4.0, -2.2),
            (3, 4.8, 6.0, 10.5), (20, 24.5, -6.0, -4.2), (-6, -1.5, 5.0, 6.8)]
    boxes = [(x0, x1, y0, y1, 0.15, 1.5) for x0, x1, y0, y1 in cars]
    boxes.append((-20.0, 20.0, 14.0, 14.4, 0.0, 3.0))  # the wall
    kind_of_box = [1] * len(cars) + [2]
    t_best = t_ground.copy()
    kind = np.zeros(len(d), dtype=np.int64)
    for (x0, x1, y0, y1, b0, b1), k in zip(boxes, kind_of_box):
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        zg = ground_z(cx, cy, grade_x, grade_y)
        lo = np.array([x0, y0, zg + b0])
        hi = np.array([x1, y1, zg + b1])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = lo / d, hi / d
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (t_far >= t_near) & (t_near > 0) & (t_near < t_best)
        t_best[hit] = t_near[hit]
        kind[hit] = k
    keep = np.isfinite(t_best) & (t_best < 60.0)
    pts = d[keep] * t_best[keep, None]
    kind = kind[keep]
    pts = pts + rng.normal(scale=noise, size=pts.shape)
    height = pts[:, 2] - ground_z(pts[:, 0], pts[:, 1], grade_x, grade_y)
    return pts.astype(np.float32), kind == 0, height, kind


@pytest.fixture(scope="module")
def scene():
    return lidar_scene()


def small_pair(seed=0, n_bad=5, with_flow=True):
    """A ScanPair of the synthetic scene and its copy moved 0.5 m forward, with NaN rows in both."""
    pts, is_ground, _, _ = lidar_scene(seed=seed, n_beams=16, n_azimuth=360)
    pc1 = pts.copy()
    pc2 = (pts - np.array([0.5, 0.0, 0.0], dtype=np.float32)).astype(np.float32)
    bad = np.random.default_rng(seed).choice(len(pc1), n_bad, replace=False)
    pc1[bad] = np.nan
    pc2[bad[:2], 1] = np.inf
    flow = np.tile(np.array([-0.5, 0.0, 0.0], dtype=np.float32), (len(pc1), 1))
    kwargs = dict(flow=flow, flow_kind="gt") if with_flow else {}
    return ScanPair(pc1=pc1, pc2=pc2, ground1=is_ground, ground2=is_ground.copy(), name="synthetic", **kwargs), bad


# ---------------------------------------------------------------- crop

def test_crop_box_and_radius_bounds():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-60, 60, size=(5000, 3)).astype(np.float32)
    box = crop_mask(pts, mode="box", limit=35.0)
    assert np.all(np.maximum(np.abs(pts[box, 0]), np.abs(pts[box, 1])) < 35.0)
    assert np.all(np.maximum(np.abs(pts[~box, 0]), np.abs(pts[~box, 1])) >= 35.0)
    cube = crop_mask(pts, mode="box", limit=35.0, z_limit=35.0)
    assert np.array_equal(cube, np.abs(pts).max(axis=1) < 35.0)  # RSF's max(|x|,|y|,|z|) < 35
    disc = crop_mask(pts, mode="radius", limit=20.0)
    r = np.hypot(pts[:, 0], pts[:, 1])
    assert np.array_equal(disc, r < 20.0)
    assert 0 < disc.sum() < box.sum()


def test_crop_known_points_and_invalid_rows():
    pts = np.array(
        [[34.99, -34.99, 90.0], [35.0, 0.0, 0.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0],
         [24.0, 25.0, 0.0]],
        dtype=np.float32,
    )
    assert crop_mask(pts).tolist() == [True, False, True, False, False, True]
    assert crop_mask(pts, z_limit=5.0).tolist() == [False, False, True, False, False, True]
    assert crop_mask(pts, mode="radius", limit=35.0).tolist() == [False, False, True, False, False, True]


def test_crop_front_view():
    ang = np.radians(np.array([0.0, 44.0, 46.0, -44.0, -46.0, 180.0, 95.0]))
    pts = np.stack([10 * np.cos(ang), 10 * np.sin(ang), np.zeros_like(ang)], axis=1).astype(np.float32)
    assert crop_mask(pts, front_only=True).tolist() == [True, True, False, True, False, False, False]
    wide = crop_mask(pts, front_only=True, front_fov_deg=200.0)
    assert wide.tolist() == [True, True, True, True, True, False, False]  # x > 0 still required


def test_crop_bad_input():
    with pytest.raises(ValueError, match="shape"):
        crop_mask(np.zeros((4, 2), dtype=np.float32))
    with pytest.raises(ValueError, match="mode"):
        crop_mask(np.zeros((4, 3), dtype=np.float32), mode="cube")
    with pytest.raises(ValueError, match="limit"):
        crop_mask(np.zeros((4, 3), dtype=np.float32), limit=-1.0)


# ---------------------------------------------------------------- sampling

def test_sampling_deterministic_sorted_and_in_mask():
    mask = np.random.default_rng(1).random(10_000) < 0.3
    a = sample_indices(mask, 1000, seed=7)
    b = sample_indices(mask, 1000, seed=7)
    c = sample_indices(mask, 1000, seed=8)
    assert a.dtype == np.int64 and a.shape == (1000,)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.diff(a) > 0)  # sorted and distinct
    assert mask[a].all()
    d = sample_indices(500, 100, seed=0)
    assert d.min() >= 0 and d.max() < 500 and len(np.unique(d)) == 100


def test_sampling_fewer_points_than_asked():
    mask = np.zeros(100, dtype=bool)
    mask[[3, 10, 42, 77, 99]] = True
    idx = sample_indices(mask, 12, seed=0)
    assert idx.shape == (12,)
    assert set(idx.tolist()) == {3, 10, 42, 77, 99}  # every available row, padded by repeats
    assert np.all(np.diff(idx) >= 0)
    assert np.array_equal(idx, sample_indices(mask, 12, seed=0))


def test_sampling_bad_input():
    with pytest.raises(ValueError, match="no rows"):
        sample_indices(np.zeros(10, dtype=bool), 5)
    with pytest.raises(ValueError, match="positive"):
        sample_indices(10, 0)
    with pytest.raises(ValueError, match="bool mask"):
        sample_indices(np.ones(10, dtype=np.int64), 5)


# ---------------------------------------------------------------- normals

def angle_deg(a, b):
    cos = np.abs(np.einsum("ij,ij->i", a, b)) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_normals_on_a_tilted_plane():
    rng = np.random.default_rng(0)
    uv = rng.uniform(-5, 5, size=(3000, 2))
    n_true = np.array([0.1, -0.2, 1.0])
    n_true /= np.linalg.norm(n_true)
    e1 = np.cross(n_true, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_true, e1)
    pts = (np.array([0.0, 0.0, -2.0]) + uv[:, :1] * e1 + uv[:, 1:] * e2).astype(np.float32)
    nrm = estimate_normals(pts, knn=20)
    assert nrm.dtype == np.float32 and nrm.shape == pts.shape
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    assert np.percentile(angle_deg(nrm, np.tile(n_true, (len(pts), 1))), 95) < 1.0
    # The plane is below the sensor, so every normal must point up, towards it.
    assert np.all(nrm @ n_true > 0)


def test_normals_on_a_sphere_point_at_the_sensor_inside():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(4000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    centre = np.array([20.0, 0.0, 0.0])
    pts = (centre + 3.0 * v).astype(np.float32)
    nrm = estimate_normals(pts, knn=30)
    assert np.median(angle_deg(nrm, v)) < 2.0
    to_sensor = -pts.astype(np.float64)
    assert np.all(np.einsum("ij,ij->i", nrm, to_sensor) >= -1e-6)
    # Oriented towards the sensor at the centre instead, they are the inward radii.
    inward = estimate_normals(pts, knn=30, sensor_origin=tuple(centre))
    assert np.mean(np.einsum("ij,ij->i", inward, -v) > 0.9) > 0.95


def test_normals_radius_mode_and_degenerate_neighbourhoods():
    rng = np.random.default_rng(2)
    plane = np.c_[rng.uniform(-2, 2, (500, 2)), np.full(500, -1.5)]
    lonely = np.array([[30.0, 0.0, 5.0], [0.0, -40.0, 2.0]])
    pts = np.vstack([plane, lonely]).astype(np.float32)
    nrm = estimate_normals(pts, knn=30, radius=0.5)
    assert np.isfinite(nrm).all()
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    assert np.all(np.abs(nrm[:500, 2]) > 0.99)
    # The two isolated points have no neighbourhood: they get the direction to the sensor.
    expected = -lonely / np.linalg.norm(lonely, axis=1, keepdims=True)
    assert np.allclose(nrm[500:], expected, atol=1e-5)
    two = estimate_normals(np.array([[1.0, 0, 0], [0, 0, 0]], dtype=np.float32))
    assert np.allclose(two, [[-1, 0, 0], [0, 0, 1]])
    assert estimate_normals(np.zeros((0, 3), dtype=np.float32)).shape == (0, 3)


def test_normals_bad_input():
    with pytest.raises(ValueError, match="non-finite"):
        estimate_normals(np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]], dtype=np.float32))
    with pytest.raises(ValueError, match="knn"):
        estimate_normals(np.zeros((5, 3), dtype=np.float32), knn=2)


# ---------------------------------------------------------------- ground

def precision_recall(pred, ref):
    tp = np.count_nonzero(pred & ref)
    return tp / max(np.count_nonzero(pred), 1), tp / max(np.count_nonzero(ref), 1)


@pytest.mark.parametrize("grade_x, grade_y", [(0.03, 0.01), (-0.04, 0.02), (0.0, 0.0)])
def test_sector_ground_on_a_sloped_synthetic_scene(grade_x, grade_y):
    pts, is_ground, height, kind = lidar_scene(grade_x=grade_x, grade_y=grade_y)
    assert (kind == 1).sum() > 500 and (kind == 2).sum() > 500  # the scene has cars and a wall
    g = ground_mask(pts)
    precision, recall = precision_recall(g, is_ground)
    assert precision > 0.95 and recall > 0.95, (precision, recall)
    assert not g[(kind > 0) & (height > 0.3)].any()  # car sides and the wall above 0.3 m stay


def test_sector_ground_beats_a_height_cut_on_a_slope():
    pts, is_ground, _, _ = lidar_scene(grade_x=0.04, grade_y=0.0)
    sectors = precision_recall(ground_mask(pts), is_ground)
    cut = precision_recall(ground_mask(pts, method="height", height_cut=-1.4), is_ground)
    assert min(sectors) > 0.95
    assert min(cut) < 0.93  # the road rises above the cut ahead and sinks below the sensor behind


def test_ransac_ground_finds_the_plane(scene):
    pts, is_ground, height, kind = scene
    g = ground_mask(pts, method="ransac")
    precision, recall = precision_recall(g, is_ground)
    assert precision > 0.95 and recall > 0.95
    assert not g[(kind > 0) & (height > 0.3)].any()


def test_height_and_none_methods_and_invalid_rows():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 3, size=(1000, 3)).astype(np.float32)
    pts[::97] = np.nan
    finite = np.isfinite(pts).all(axis=1)
    h = ground_mask(pts, method="height", height_cut=-1.4)
    assert np.array_equal(h, finite & (np.nan_to_num(pts[:, 2], nan=0.0) <= -1.4))
    assert np.array_equal(ground_mask(pts, method="height", height_cut=0.5)[finite], pts[finite, 2] <= 0.5)
    assert not ground_mask(pts, method="none").any()
    assert not ground_mask(pts)[~finite].any()


def test_ground_is_deterministic_and_handles_tiny_inputs(scene):
    pts = scene[0]
    assert np.array_equal(ground_mask(pts, seed=3), ground_mask(pts, seed=3))
    tiny = np.array([[5.0, 0.0, -1.7], [6.0, 1.0, -1.7], [5.0, 2.0, -1.7], [5.0, 1.0, 0.5]], dtype=np.float32)
    assert ground_mask(tiny).tolist() == [True, True, True, False]
    assert ground_mask(np.zeros((0, 3), dtype=np.float32)).shape == (0,)


def test_ground_bad_input():
    pts = np.zeros((10, 3), dtype=np.float32)
    with pytest.raises(ValueError, match="method"):
        ground_mask(pts, method="patchwork")
    with pytest.raises(ValueError, match="distance"):
        ground_mask(pts, distance=0.0)
    with pytest.raises(ValueError, match="ring_edges"):
        GroundParams(ring_edges=(0.0, 5.0, 3.0))


# ---------------------------------------------------------------- the preprocess stage

def test_preprocess_index_map_and_masks():
    pair, bad = small_pair()
    cfg = PreprocessConfig(n_points=1024, normals_knn=16)
    out = preprocess(pair, cfg)
    assert isinstance(out, PreparedPair)
    assert out.pc1.shape == (1024, 3) and out.pc2.shape == (1024, 3)
    assert np.array_equal(out.pc1, pair.pc1[out.idx1])
    assert np.array_equal(out.pc2, pair.pc2[out.idx2])
    assert np.array_equal(out.flow, pair.flow[out.idx1])
    assert out.ground1.shape == (pair.pc1.shape[0],) and out.crop2.shape == (pair.pc2.shape[0],)
    # No ground, no out-of-crop and no invalid row enters the outputs.
    for k in ("1", "2"):
        idx = getattr(out, "idx" + k)
        assert getattr(out, "crop" + k)[idx].all()
        assert not getattr(out, "ground" + k)[idx].any()
        assert np.isfinite(getattr(out, "pc" + k)).all()
        assert np.isfinite(getattr(out, "normals" + k)).all()
    assert not np.isin(out.idx1, bad).any()
    assert not np.isin(out.idx2, bad[:2]).any()
    assert not out.ground1[bad].any() and not out.crop1[bad].any()
    assert np.all(np.abs(out.pc1[:, :2]).max(axis=1) < cfg.crop_limit)
    assert set(out.timings) == {"ground", "crop", "sample", "normals"}
    assert all(v >= 0 for v in out.timings.values())
    # Normals point towards the sensor.
    assert np.all(np.einsum("ij,ij->i", out.normals1, -out.pc1) >= -1e-5)


def test_preprocess_keeps_all_points_when_n_points_is_zero():
    pair, _ = small_pair(with_flow=False)
    out = preprocess(pair, PreprocessConfig(n_points=0, normals_knn=10))
    keep = out.crop1 & ~out.ground1
    assert np.array_equal(out.idx1, np.flatnonzero(keep))
    assert out.flow is None and out.flow_kind == "none"


def test_preprocess_file_ground_and_fitted_ground_agree_on_the_synthetic_scene():
    pair, _ = small_pair()
    fitted = preprocess(pair, PreprocessConfig(n_points=512, normals_knn=10))
    from_file = preprocess(pair, PreprocessConfig(n_points=512, normals_knn=10, use_file_ground=True))
    assert np.array_equal(from_file.ground1, pair.ground1 & pair.valid1)
    precision, recall = precision_recall(fitted.ground1, pair.ground1)
    assert precision > 0.9 and recall > 0.9


@pytest.mark.parametrize("name", sorted(PREPROCESS_PRESETS))
def test_every_preset_runs_at_a_tiny_size(name):
    pair, _ = small_pair()
    cfg = PREPROCESS_PRESETS[name]
    out = preprocess(pair, name)
    n = cfg.n_points
    assert out.config is cfg
    assert out.pc1.shape == (n, 3) and out.normals2.shape == (n, 3)
    assert np.array_equal(out.pc1, pair.pc1[out.idx1])


def test_preprocess_seed_is_deterministic():
    pair, _ = small_pair()
    cfg = PreprocessConfig(n_points=300, normals_knn=10, seed=5)
    a, b = preprocess(pair, cfg), preprocess(pair, cfg)
    assert np.array_equal(a.idx1, b.idx1) and np.array_equal(a.normals2, b.normals2)
    assert not np.array_equal(a.idx1, preprocess(pair, PreprocessConfig(n_points=300, normals_knn=10, seed=6)).idx1)


def test_preprocess_clear_error_when_nothing_survives():
    pts = np.array([[50.0, 0.0, 0.0], [0.0, 60.0, 1.0], [np.nan, 0, 0]], dtype=np.float32)
    pair = ScanPair(pc1=pts, pc2=pts.copy(), name="far")
    with pytest.raises(ValueError, match=r"pair 'far'.*pc1.*3 rows, 2 finite, 0 inside the crop"):
        preprocess(pair, "fast")
    with pytest.raises(ValueError, match="unknown preprocess preset"):
        preprocess(pair, "waymo")


def test_preprocess_rejects_camera_frame_and_bad_configs():
    pts = np.zeros((10, 3), dtype=np.float32)
    with pytest.raises(ValueError, match="lidar frame"):
        preprocess(ScanPair(pc1=pts, pc2=pts, frame="camera"), "fast")
    with pytest.raises(ValueError, match="crop_limit"):
        PreprocessConfig(crop_limit=0.0)
    with pytest.raises(ValueError, match="n_points"):
        PreprocessConfig(n_points=-1)
    with pytest.raises(FrozenInstanceError):
        PREPROCESS_PRESETS["fast"].n_points = 10  # type: ignore[misc]


def test_prepared_pair_checks_shapes():
    pair, _ = small_pair()
    out = preprocess(pair, "fast")
    with pytest.raises(ValueError, match="normals1"):
        PreparedPair(**{**out.__dict__, "normals1": out.normals1[:-1]})
    with pytest.raises(ValueError, match="idx2"):
        PreparedPair(**{**out.__dict__, "idx2": out.idx2 + len(out.ground2)})


# ---------------------------------------------------------------- real data

AV2_PAIR = Path("av2-api") / "derived" / "7fab2350_315966265259836000_pair.npz"
KITTI_3DSFL = Path("3dsflabelling") / "lidarKITTI_Scene_Flow_Example" / "00_pair_0"


@pytest.mark.realdata
def test_ground_fit_on_real_argoverse2_pair(shared_data):
    path = shared_data / AV2_PAIR
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    with np.load(path) as d:
        pts, ref = d["pc1"], d["is_ground_0"]
    box = crop_mask(pts, limit=35.0)
    precision, recall = precision_recall(ground_mask(pts) & box, ref & box)
    # Measured 0.980 / 0.945 (reference: AV2's map-based is_ground_0).
    assert precision >= 0.95 and recall >= 0.92, (precision, recall)


@pytest.mark.realdata
def test_ground_fit_on_real_kitti_scan(shared_data):
    folder = shared_data / KITTI_3DSFL
    if not (folder / "pc1_raw.npy").is_file():
        pytest.skip(f"{folder} is absent")
    pts = np.load(folder / "pc1_raw.npy")
    ref = np.load(folder / "ground1_mask.npy")
    box = crop_mask(pts, limit=35.0)
    precision, recall = precision_recall(ground_mask(pts) & box, ref & box)
    # Measured 0.971 / 0.942 (reference: the 3DSFLabelling authors' own ground masks).
    assert precision >= 0.94 and recall >= 0.91, (precision, recall)


@pytest.mark.realdata
def test_preprocess_real_argoverse2_pair(shared_data):
    path = shared_data / AV2_PAIR
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    with np.load(path) as d:
        pair = ScanPair(pc1=d["pc1"], pc2=d["pc2"], flow=d["flow"], flow_kind="gt", dynamic=d["dynamic"])
    out = preprocess(pair, "argoverse2")
    assert out.pc1.shape == (8192, 3) and len(np.unique(out.idx1)) == 8192
    assert np.array_equal(out.pc1, pair.pc1[out.idx1])
    # Most moving points are objects above the ground, so the ground removal must keep them.
    dyn_kept = np.count_nonzero(pair.dynamic & out.crop1 & ~out.ground1)
    assert dyn_kept >= 0.8 * np.count_nonzero(pair.dynamic & out.crop1)


def test_normals_on_demand_are_the_selected_rows_estimate_computed_once():
    from scipy.spatial import cKDTree

    from sfl_core.preprocess.normals import NormalsOnDemand

    rng = np.random.default_rng(5)
    wall = np.c_[np.full(800, 6.0), rng.uniform(-4, 4, 800), rng.uniform(-1.5, 1.5, 800)]
    floor = np.c_[rng.uniform(0, 6, 800), rng.uniform(-4, 4, 800), np.full(800, -1.6)]
    pts = np.vstack([wall, floor]).astype(np.float32)
    sensor = (0.5, -0.2, 0.3)
    lazy = NormalsOnDemand(pts, knn=12, sensor_origin=sensor, tree=cKDTree(pts.astype(np.float64)))
    assert lazy.shape == (1600, 3) and len(lazy) == 1600
    rows = rng.integers(0, 1600, size=(300,))  # repeats on purpose
    got = lazy[rows]
    want = estimate_normals(pts, knn=12, sensor_origin=sensor, at=rows).astype(np.float64)
    np.testing.assert_array_equal(got, want)
    assert lazy._known.sum() == len(np.unique(rows))  # only the rows asked for were computed
    again = lazy[rows[::-1]]
    np.testing.assert_array_equal(again, want[::-1])
    # A wall at x = 6 faces the sensor at the origin side: normals point to -x (away from the
    # floor it meets at its foot).
    wall_rows = rows[(rows < 800) & (pts[rows, 2] > -1.0)]
    assert np.all(lazy[wall_rows][:, 0] < -0.99)
    with pytest.raises(ValueError, match="knn"):
        NormalsOnDemand(pts, knn=2)
    with pytest.raises(ValueError, match="non-finite"):
        NormalsOnDemand(np.vstack([pts, [[np.nan, 0, 0]]]).astype(np.float32))


def test_normals_at_selected_rows_match_the_all_rows_estimate():
    # A scan-like cloud: a wall, a floor and a sphere, so neighbourhoods differ in shape.
    rng = np.random.default_rng(4)
    wall = np.c_[np.full(1500, 6.0), rng.uniform(-4, 4, 1500), rng.uniform(-1.5, 1.5, 1500)]
    floor = np.c_[rng.uniform(0, 6, 1500), rng.uniform(-4, 4, 1500), np.full(1500, -1.6)]
    v = rng.normal(size=(1500, 3))
    ball = np.array([3.0, 2.0, 0.0]) + 0.8 * v / np.linalg.norm(v, axis=1, keepdims=True)
    pts = np.vstack([wall, floor, ball]).astype(np.float32)
    rows = np.sort(rng.choice(len(pts), 600, replace=False))
    for radius in (None, 0.6):
        every = estimate_normals(pts, knn=20, radius=radius)
        picked = estimate_normals(pts, knn=20, radius=radius, at=rows)
        assert picked.shape == (600, 3) and picked.dtype == np.float32
        assert np.percentile(angle_deg(picked, every[rows]), 99) < 1.0
        # Same orientation rule: towards the sensor.
        assert np.all(np.einsum("ij,ij->i", picked, -pts[rows].astype(np.float64)) >= -1e-6)
    lonely = np.vstack([pts[:50], [[30.0, 0.0, 5.0]]]).astype(np.float32)
    out = estimate_normals(lonely, knn=20, radius=0.3, at=np.array([50]))
    assert np.allclose(out[0], -lonely[50] / np.linalg.norm(lonely[50]), atol=1e-5)
    assert estimate_normals(pts, at=np.zeros(0, dtype=np.int64)).shape == (0, 3)
    with pytest.raises(ValueError, match="outside"):
        estimate_normals(pts, at=np.array([len(pts)]))
    with pytest.raises(ValueError, match="row indices"):
        estimate_normals(pts, at=np.array([0.5]))
