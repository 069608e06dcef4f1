"""The auto-labeller: fit file round trip, flow consistency, rigidity, observer hook, presets."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from sfl_core.labeller.fit import load_fit, save_fit
from sfl_core.labeller.flow import box_transforms, rigid_flow
from sfl_core.ops.so3 import is_rigid, so3_log, yaw_rotation
from sfl_core.synthetic import simulate_pair
from sfl_core.synthetic.scene import CLASS_CAR, CLASS_TRUCK


@pytest.fixture(scope="module")
def tiny():
    return simulate_pair("tiny", seed=3)


@pytest.fixture(scope="module")
def tiny_fit(tiny):
    import torch

    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    return estimate(tiny.pair, "fast")


def test_fit_file_round_trip_and_version(tmp_path, tiny_fit):
    path = save_fit(tmp_path / "fit.npz", tiny_fit)
    assert path.with_suffix(".json").is_file()
    back = load_fit(path)
    for name in ("ego_T", "boxes", "box_T", "motion_prob", "kept", "point_box", "flow", "loss_history"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tiny_fit, name), err_msg=name)
    assert back.config == tiny_fit.config and back.info["iterations"] == tiny_fit.info["iterations"]
    bad = tmp_path / "other.npz"
    np.savez(bad, flow=np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="other.npz: not an sfl motion fit"):
        load_fit(bad)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="garbage.npz"):
        load_fit(garbage)


def test_fit_carries_the_labellers_ground_mask_and_files_keep_it_when_present(tmp_path, tiny, tiny_fit):
    from sfl_core.labeller.config import LABELLER_PRESETS
    from sfl_core.preprocess import preprocess

    want = preprocess(tiny.pair, LABELLER_PRESETS["fast"].preprocess).ground1
    assert tiny_fit.ground1 is not None and tiny_fit.ground1.dtype == np.bool_
    np.testing.assert_array_equal(tiny_fit.ground1, want)
    assert tiny_fit.ground1.any() and not tiny_fit.ground1.all()
    back = load_fit(save_fit(tmp_path / "with.npz", tiny_fit))
    np.testing.assert_array_equal(back.ground1, tiny_fit.ground1)
    # Fits without it (older files, fits made elsewhere) still save and load.
    without = dataclasses.replace(tiny_fit, ground1=None)
    path = save_fit(tmp_path / "without.npz", without)
    with np.load(path) as z:
        assert "ground1" not in z.files
    back = load_fit(path)
    assert back.ground1 is None
    np.testing.assert_array_equal(back.flow, tiny_fit.flow)
    with pytest.raises(ValueError, match="ground1"):
        dataclasses.replace(tiny_fit, ground1=tiny_fit.ground1[:-1])
    with pytest.raises(ValueError, match="ground1"):
        dataclasses.replace(tiny_fit, ground1=tiny_fit.ground1.astype(np.uint8))


def test_fit_rejects_inconsistent_arrays(tiny_fit):
    with pytest.raises(ValueError, match="point_box"):
        dataclasses.replace(tiny_fit, point_box=tiny_fit.point_box[:-1])
    if tiny_fit.n_kept < len(tiny_fit.kept):
        not_kept = int(np.flatnonzero(~tiny_fit.kept)[0])
        pb = tiny_fit.point_box.copy()
        pb[0] = not_kept
        with pytest.raises(ValueError, match="not kept"):
            dataclasses.replace(tiny_fit, point_box=pb)


def test_flow_covers_every_row_and_is_rigid_per_box(tiny, tiny_fit):
    pair = tiny.pair
    fit = tiny_fit
    assert fit.flow.shape == pair.pc1.shape and fit.flow.dtype == np.float32
    assert np.isfinite(fit.flow[pair.valid1]).all()
    assert is_rigid(fit.ego_T, atol=1e-6) and all(is_rigid(T, atol=1e-6) for T in fit.box_T)
    # Background rows move by exactly the ego transform.
    bg = pair.valid1 & (fit.point_box < 0)
    ego_flow = pair.pc1[bg] @ fit.ego_T[:3, :3].T + fit.ego_T[:3, 3] - pair.pc1[bg]
    np.testing.assert_allclose(fit.flow[bg], ego_flow, atol=1e-4)
    # Points of one box keep their pairwise distances.
    for k in np.flatnonzero(fit.kept):
        rows = np.flatnonzero(fit.point_box == k)[:50]
        a, b = pair.pc1[rows], pair.pc1[rows] + fit.flow[rows]
        da = np.linalg.norm(a[:, None] - a[None], axis=-1)
        db = np.linalg.norm(b[:, None] - b[None], axis=-1)
        np.testing.assert_allclose(da, db, atol=2e-4)
    assert fit.dynamic.sum() == (fit.point_box >= 0).sum()


def test_nan_rows_get_nan_flow_and_keep_alignment(tiny):
    import torch

    from sfl_core.pipeline import estimate
    from sfl_core.types import ScanPair

    torch.set_num_threads(1)
    pc1 = tiny.pair.pc1.copy()
    pc1[[5, 17]] = np.nan
    pair = ScanPair(pc1=pc1, pc2=tiny.pair.pc2)
    fit = estimate(pair, "fast")
    assert np.isnan(fit.flow[[5, 17]]).all()
    assert np.isfinite(np.delete(fit.flow, [5, 17], axis=0)).all()
    assert fit.point_box[[5, 17]].tolist() == [-1, -1]


def test_box_transforms_compose_ego_then_motion_about_centre():
    rng = np.random.default_rng(0)
    ego = np.eye(4)
    ego[:3, :3] = yaw_rotation(0.05)
    ego[:3, 3] = [1.0, -0.2, 0.03]
    boxes = np.array([[5.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.3]])
    motion = np.array([[0.1, 0.7, -0.4]])
    T = box_transforms(ego, boxes, motion)[0]
    # The naive reference: apply ego, then rotate about the ego-moved centre, then translate.
    c_e = ego[:3, :3] @ boxes[0, :3] + ego[:3, 3]
    p = rng.normal(size=(10, 3)) + boxes[0, :3]
    ref = []
    for q in p:
        qe = ego[:3, :3] @ q + ego[:3, 3]
        ref.append(yaw_rotation(0.1) @ (qe - c_e) + c_e + np.array([0.7, -0.4, 0.0]))
    np.testing.assert_allclose(p @ T[:3, :3].T + T[:3, 3], np.array(ref), atol=1e-12)
    # The box centre moves by the ego motion plus the translation only.
    np.testing.assert_allclose(T[:3, :3] @ boxes[0, :3] + T[:3, 3], c_e + [0.7, -0.4, 0.0], atol=1e-12)
    flow = rigid_flow(p.astype(np.float32), np.ones(10, bool), ego, T[None], np.zeros(10, np.int64))
    np.testing.assert_allclose(flow, (np.array(ref) - p).astype(np.float32), atol=1e-5)


def test_observer_hook_sees_progress(tiny):
    import torch

    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    seen = []
    fit = estimate(tiny.pair, "fast", on_step=seen.append, step_every=5)
    assert len(seen) >= 3
    its = [s["iteration"] for s in seen]
    assert its == sorted(its) and its[0] == 0
    last = seen[-1]
    assert last["boxes"].shape[1] == 7 and last["motion_prob"].shape == (len(last["boxes"]),)
    assert last["warped"].shape[1] == 3 and last["ego_T"].shape == (4, 4)
    assert np.isfinite(last["loss"]) and fit.info["iterations"] >= its[-1]


def test_ego_recovered_on_a_static_scene():
    import torch

    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import SCENE_PRESETS

    torch.set_num_threads(1)
    cfg = dataclasses.replace(SCENE_PRESETS["tiny"], n_moving=(0, 0), n_pedestrians=(0, 0), name="static")
    sim = simulate_pair(cfg, seed=5)
    fit = estimate(sim.pair, "kitti")
    d = np.linalg.inv(sim.pair.ego_T) @ fit.ego_T
    assert np.degrees(np.linalg.norm(so3_log(d[:3, :3]))) < 0.05
    assert np.linalg.norm(d[:3, 3]) < 0.01


@pytest.mark.parametrize("preset", ["kitti", "argoverse2", "nuscenes", "fast"])
def test_every_preset_runs_tiny(tiny, preset):
    import torch

    from sfl_core.labeller.config import LABELLER_PRESETS, LabellerConfig
    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    cfg = LABELLER_PRESETS[preset]
    small = dataclasses.replace(
        cfg, preprocess=dataclasses.replace(cfg.preprocess, n_points=1024),
        optimize=dataclasses.replace(cfg.optimize, iterations=12),
    )
    fit = estimate(tiny.pair, small)
    assert fit.flow.shape == tiny.pair.pc1.shape and fit.info["iterations"] <= 12
    assert LabellerConfig.from_dict(small.to_dict()) == small


def test_fit_keeps_only_non_empty_boxes(tiny_fit):
    assert (tiny_fit.box_points > 0).all() or tiny_fit.kept[tiny_fit.box_points == 0].all()
    assert tiny_fit.point_box.max() < len(tiny_fit.boxes)


def test_moving_vehicles_are_found_and_their_motion_recovered():
    import torch

    from sfl_core.metrics import evaluation_mask
    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    sim = simulate_pair("benchmark", seed=5)
    fit = estimate(sim.pair, "kitti")
    mask = evaluation_mask(sim.pair.pc1, ground=sim.pair.ground1)
    recovered = 0
    for k in np.flatnonzero(sim.moving & np.isin(sim.object_classes, (CLASS_CAR, CLASS_TRUCK))):
        rows = mask & (sim.pair.instances == sim.instance_ids[k])
        if rows.sum() < 30:
            continue
        inside = fit.point_box[rows]
        if (inside >= 0).mean() < 0.7:
            continue
        err = np.linalg.norm(fit.flow[rows] - sim.pair.flow[rows], axis=1).mean()
        recovered += int(err < 0.10)
    assert recovered >= 2
    # Static points are not moved by spurious boxes.
    static = mask & ~sim.pair.dynamic
    assert np.linalg.norm(fit.flow[static] - sim.pair.flow[static], axis=1).mean() < 0.01


@pytest.mark.parametrize("change", [
    {"alpha_rule": "anneal"}, {"alpha_rule": "paper"}, {"alpha_rule": "official"},
    {"w_reverse": 0.5}, {"motion_solver": "adam"},
])
def test_documented_switches_run(tiny, change):
    import torch

    from sfl_core.labeller.config import LABELLER_PRESETS
    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    cfg = LABELLER_PRESETS["fast"]
    cfg = dataclasses.replace(cfg, optimize=dataclasses.replace(cfg.optimize, iterations=15, **change))
    fit = estimate(tiny.pair, cfg)
    assert np.isfinite(fit.loss_history).all() and np.isfinite(fit.flow[tiny.pair.valid1]).all()
    if "w_reverse" in change:
        assert fit.info["terms"]["reverse"] > 0


@pytest.mark.parametrize("code", [
    "import sfl_core.labeller.config",
    "from sfl_core.labeller.config import LABELLER_PRESETS, resolve_labeller_config; resolve_labeller_config('kitti')",
    "import sfl_core; sfl_core.LABELLER_PRESETS['fast'].to_dict()",
])
def test_configs_and_presets_import_without_torch(code):
    check = code + "\nimport sys\nbad = [m for m in ('torch', 'open3d') if m in sys.modules]\nassert not bad, bad"
    result = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_config_stored_before_the_completion_settings_still_reads():
    from sfl_core.labeller.config import LABELLER_PRESETS, LabellerConfig

    stored = LABELLER_PRESETS["nuscenes"].to_dict()
    for key in ("complete_margin", "complete_min_points", "complete_min_gain", "complete_max_probe",
                "complete_band", "complete_face_share", "complete_extend_tolerance"):
        del stored["keep"][key]
    assert LabellerConfig.from_dict(stored) == LABELLER_PRESETS["nuscenes"]
    with pytest.raises(ValueError, match="KeepConfig"):
        LabellerConfig.from_dict({"keep": {"complete_sideways": 1.0}})


def test_optimize_config_rejects_bad_switches():
    from sfl_core.labeller.config import OptimizeConfig

    with pytest.raises(ValueError, match="alpha_rule"):
        OptimizeConfig(alpha_rule="sideways")
    with pytest.raises(ValueError, match="motion_solver"):
        OptimizeConfig(motion_solver="newton")


@pytest.mark.parametrize("vertical", ["surfaces", "none"])
def test_vertical_modes_run_and_bad_mode_is_refused(tiny, vertical):
    import torch

    from sfl_core.labeller.config import LABELLER_PRESETS, KeepConfig
    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    cfg = LABELLER_PRESETS["fast"]
    fit = estimate(tiny.pair, dataclasses.replace(cfg, keep=dataclasses.replace(cfg.keep, vertical=vertical)))
    assert np.isfinite(fit.flow[tiny.pair.valid1]).all()
    with pytest.raises(ValueError, match="vertical"):
        KeepConfig(vertical="up")


def test_ego_init_survives_a_fifth_of_the_scene_moving_together():
    # Benchmark scene 21: seven vehicles, a fifth of the sampled points, pull plain ICP from a
    # good coarse start to a motion 0.4 m off; the fine-only refinement of that start is kept.
    from sfl_core.labeller.config import LABELLER_PRESETS
    from sfl_core.labeller.ego import estimate_ego
    from sfl_core.preprocess import preprocess

    cfg = LABELLER_PRESETS["kitti"]
    pair = simulate_pair("benchmark", seed=21).pair
    prep = preprocess(pair, cfg.preprocess)

    def error(ego_cfg):
        T, report = estimate_ego(prep.pc1, prep.pc2, config=ego_cfg, tgt_normals=prep.normals2)
        return float(np.linalg.norm((np.linalg.inv(pair.ego_T) @ T)[:3, 3])), report

    err, report = error(cfg.ego)
    assert err < 0.03 and report["chosen"] == "fine_icp_from_coarse"  # the polish refines it later
    plain, _ = error(dataclasses.replace(cfg.ego, fine_from_coarse=False))
    assert plain > 0.2
