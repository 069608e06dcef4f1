"""Tests for sfl_core.augment: noisy motions and exact labels (paper sections 3.3-3.4).

Most tests use an exact MotionFit built from a synthetic scene's ground truth; one uses a fit of
the real Argoverse 2 pair in ../shared/data when present.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.linalg import expm
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from sfl_core.augment import (
    AUGMENT_PRESETS, AugmentConfig, augment, generate_labels, label_variants, make_label, resolve_augment_config,
    variant_rng,
)
from sfl_core.augment.noise import draw_noise, standard_draws
from sfl_core.labeller.fit import MotionFit
from sfl_core.ops.so3 import hat, is_rigid, so3_log
from sfl_core.synthetic import simulate_pair

F32_ATOL = 5e-5  # float32 rounding of coordinates up to ~40 m, with margin.
NAN_ROWS = (5, 17, 400)


def fit_from_truth(sp, nan_rows=NAN_ROWS) -> tuple[np.ndarray, MotionFit]:
    """Source rows (with a few non-finite rows) and the exact fit of a synthetic pair's truth."""
    pair = sp.pair
    pc1 = pair.pc1.copy()
    pc1[list(nan_rows)] = np.nan
    K = len(sp.boxes1)
    inst = pair.instances
    moving_row = (inst >= 0) & sp.moving[np.maximum(inst, 0)]
    point_box = np.where(moving_row, inst, -1).astype(np.int64)
    point_box[list(nan_rows)] = -1
    flow = pair.flow.copy()
    flow[list(nan_rows)] = np.nan
    fit = MotionFit(
        ego_T=sp.ego_T.copy(), boxes=sp.boxes1.copy(), box_T=sp.box_T.copy(),
        motion_prob=np.where(sp.moving, 1.0, 0.0), kept=sp.moving.copy(),
        box_points=np.bincount(inst[inst >= 0], minlength=K), point_box=point_box, flow=flow,
    )
    return pc1, fit


@pytest.fixture(scope="module")
def scene():
    sp = simulate_pair("tiny", seed=1)
    pc1, fit = fit_from_truth(sp)
    assert fit.n_kept >= 2 and (~fit.kept).any(), "the scene should have movers and a static object"
    return pc1, fit


def only(**fields) -> AugmentConfig:
    """A config with every noise off and J = 0, except ``fields``."""
    return replace(AUGMENT_PRESETS["none"], **fields)


def oracle_label(pc1: np.ndarray, fit: MotionFit, aug) -> np.ndarray:
    """Naive reference: explicit 4x4 matrices from the raw noise, one point at a time (float64)."""
    n = aug.noise
    M = Rotation.from_rotvec(n.ego_rotvec).as_matrix()
    ego = np.eye(4)
    ego[:3, :3] = fit.ego_T[:3, :3] @ M
    ego[:3, 3] = fit.ego_T[:3, 3] + n.ego_trans
    prob = np.clip(fit.motion_prob + n.prob_noise, 0.0, 1.0)
    K = len(fit.boxes)
    transforms = []
    for k in range(K):
        own = fit.box_T[k] @ np.linalg.inv(fit.ego_T)
        c = (ego @ np.append(fit.boxes[k, :3], 1.0))[:3]
        to_c, from_c = np.eye(4), np.eye(4)
        to_c[:3, 3], from_c[:3, 3] = c, -c
        spin = np.eye(4)
        cy, sy = np.cos(n.box_yaw[k]), np.sin(n.box_yaw[k])
        spin[:2, :2] = [[cy, -sy], [sy, cy]]
        shift = np.eye(4)
        shift[:3, 3] = n.box_trans[k]
        transforms.append(shift @ own @ to_c @ spin @ from_c @ ego)
    out = np.full((len(pc1), 3), np.nan)
    for i, p in enumerate(pc1):
        if not np.all(np.isfinite(p)):
            continue
        k = fit.point_box[i]
        T = transforms[k] if k >= 0 and prob[k] >= n.threshold else ego
        out[i] = (T @ np.append(p.astype(np.float64), 1.0))[:3]
    return out


def test_none_preset_label_is_the_fit_flow(scene):
    pc1, fit = scene
    lab = make_label(pc1, fit, "none", seed=4)
    assert lab.pc1.dtype == np.float32 and lab.pc1.shape == pc1.shape
    np.testing.assert_array_equal(np.isnan(lab.flow), np.isnan(fit.flow))
    np.testing.assert_allclose(lab.flow, fit.flow, atol=F32_ATOL, equal_nan=True)
    np.testing.assert_array_equal(lab.dynamic, fit.dynamic)
    np.testing.assert_allclose(lab.ego_T, fit.ego_T, atol=1e-12)
    np.testing.assert_allclose(lab.box_T, fit.box_T, atol=1e-9)


@pytest.mark.parametrize("preset", ["paper", "traditional", "none"])
@pytest.mark.parametrize("seed", [0, 7])
def test_flow_is_exactly_pc2_minus_pc1_and_rows_stay_aligned(scene, preset, seed):
    pc1, fit = scene
    lab = make_label(pc1, fit, preset, seed)
    assert np.array_equal(lab.flow, lab.pc2 - lab.pc1, equal_nan=True)
    np.testing.assert_array_equal(lab.pc1, pc1)
    bad = np.flatnonzero(~lab.valid)
    np.testing.assert_array_equal(bad, NAN_ROWS)
    assert np.isnan(lab.flow[bad]).all() and np.isfinite(lab.flow[lab.valid]).all()
    np.testing.assert_array_equal(lab.rows, np.arange(len(pc1)))


@pytest.mark.parametrize("seed", range(4))
def test_vectorised_generator_matches_naive_oracle(scene, seed):
    pc1, fit = scene
    cfg = replace(AUGMENT_PRESETS["paper"], prob_noise=0.3, threshold_min=0.8, threshold_max=1.0,
                  box_rot_deg=15.0, ego_rot_deg=10.0, ego_rot_tilt_deg=10.0)
    aug = augment(fit, cfg, seed)
    lab = generate_labels(pc1, fit, aug)
    want = oracle_label(pc1, fit, aug)
    np.testing.assert_allclose(lab.pc2, want, atol=F32_ATOL, equal_nan=True)


@settings(max_examples=25, deadline=None)
@given(
    ego_rot=st.floats(0, 10), ego_trans=st.floats(0, 1), box_rot=st.floats(0, 15), box_trans=st.floats(0, 2),
    prob=st.floats(0, 0.3), threshold=st.floats(0, 1), seed=st.integers(0, 2**32), sphere=st.booleans(),
)
def test_any_slider_setting_agrees_with_the_oracle(scene, ego_rot, ego_trans, box_rot, box_trans, prob, threshold,
                                                   seed, sphere):
    pc1, fit = scene
    cfg = AugmentConfig.from_sliders(ego_rot_deg=ego_rot, ego_trans_m=ego_trans, box_rot_deg=box_rot,
                                     box_trans_m=box_trans, prob_noise=prob, threshold=threshold,
                                     ego_axis="sphere" if sphere else "vertical-dominant")
    rows = np.arange(0, len(pc1), 9)
    aug = augment(fit, cfg, seed)
    lab = generate_labels(pc1, fit, aug, rows=rows)
    assert np.array_equal(lab.flow, lab.pc2 - lab.pc1, equal_nan=True)
    assert is_rigid(aug.box_T, atol=1e-9) and is_rigid(aug.ego_T, atol=1e-12)
    sub = replace(fit, point_box=fit.point_box[rows], flow=fit.flow[rows])
    np.testing.assert_allclose(lab.pc2, oracle_label(pc1[rows], sub, aug), atol=F32_ATOL, equal_nan=True)


def test_oracle_sees_both_dynamic_and_demoted_boxes(scene):
    # Over these seeds the oracle test exercises boxes kept dynamic and boxes demoted by P*_M < J.
    pc1, fit = scene
    cfg = replace(AUGMENT_PRESETS["paper"], prob_noise=0.3, threshold_min=0.8, threshold_max=1.0)
    states = np.array([augment(fit, cfg, s).dynamic_boxes[fit.kept] for s in range(4)])
    assert states.any() and not states.all()


def test_transforms_are_proper_with_the_right_translation(scene):
    pc1, fit = scene
    aug = augment(fit, "paper", 11)
    assert is_rigid(aug.ego_T, atol=1e-12) and is_rigid(aug.box_T, atol=1e-9)
    assert is_rigid(aug.box_local_T, atol=1e-9)
    for T in np.concatenate([aug.ego_T[None], aug.box_T]):
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(aug.ego_T[:3, :3], fit.ego_T[:3, :3] @ expm(hat(aug.noise.ego_rotvec)), atol=1e-12)
    np.testing.assert_allclose(aug.ego_T[:3, 3], fit.ego_T[:3, 3] + aug.noise.ego_trans, atol=1e-12)
    np.testing.assert_allclose(aug.box_T, aug.box_local_T @ aug.ego_T, atol=1e-12)


def test_points_of_one_box_keep_their_distances(scene):
    pc1, fit = scene
    lab = make_label(pc1, fit, replace(AUGMENT_PRESETS["paper"], threshold_min=0.0, threshold_max=0.0), 2)
    boxes = np.flatnonzero(lab.dynamic_boxes)
    assert len(boxes) >= 2
    for k in boxes:
        rows = np.flatnonzero(lab.box == k)[:600]
        before, after = pdist(lab.pc1[rows].astype(np.float64)), pdist(lab.pc2[rows].astype(np.float64))
        np.testing.assert_allclose(after, before, atol=2e-5)
        assert np.abs(lab.flow[rows] - (lab.pc2[rows] - lab.pc1[rows])).max() == 0


def test_background_and_static_boxes_move_by_exactly_the_noisy_ego(scene):
    pc1, fit = scene
    aug = augment(fit, "paper", 5)
    lab = generate_labels(pc1, fit, aug)
    static = lab.valid & ~lab.dynamic
    want = lab.pc1[static].astype(np.float64) @ aug.ego_T[:3, :3].T + aug.ego_T[:3, 3]
    np.testing.assert_allclose(lab.pc2[static], want, atol=F32_ATOL)
    # The noisy ego differs from the fitted one by a real translation, and static rows follow it.
    clean = lab.pc1[static].astype(np.float64) @ fit.ego_T[:3, :3].T + fit.ego_T[:3, 3]
    assert np.abs(lab.pc2[static] - clean).max() > 1e-3


def test_translation_noise_moves_static_points(scene):
    # The official code wrote the translation into the bottom row: static points got no
    # translation noise at all. Here they must move by exactly delta_t.
    pc1, fit = scene
    clean = make_label(pc1, fit, "none")
    aug = augment(fit, only(ego_trans_xy_m=0.2, ego_trans_z_m=0.05), 3)
    lab = generate_labels(pc1, fit, aug)
    dt = aug.noise.ego_trans
    assert np.abs(dt[:2]).max() > 0.01
    static = lab.valid & ~lab.dynamic
    np.testing.assert_allclose(lab.pc2[static] - clean.pc2[static], np.broadcast_to(dt, (static.sum(), 3)), atol=F32_ATOL)
    # Ego noise moves dynamic boxes too (they move by ego*, then their own motion).
    dyn = lab.dynamic
    assert dyn.any() and np.abs(lab.pc2[dyn] - clean.pc2[dyn]).max() > 0.01


def test_box_translation_noise_moves_its_points(scene):
    pc1, fit = scene
    clean = make_label(pc1, fit, "none")
    aug = augment(fit, only(box_trans_xy_m=0.5, box_trans_z_m=0.05), 8)
    lab = generate_labels(pc1, fit, aug)
    for k in np.flatnonzero(aug.dynamic_boxes):
        rows = lab.box == k
        delta = np.broadcast_to(aug.noise.box_trans[k], (rows.sum(), 3))
        np.testing.assert_allclose(lab.pc2[rows] - clean.pc2[rows], delta, atol=F32_ATOL)
    np.testing.assert_array_equal(lab.pc2[~lab.dynamic], clean.pc2[~lab.dynamic])


def test_ego_translation_reaches_static_points_of_a_hand_made_fit():
    # A pure-translation ego motion: the flow of a static point is that translation, nothing less.
    t = np.array([1.5, -0.25, 0.1])
    ego = np.eye(4)
    ego[:3, 3] = t
    pts = np.array([[5.0, 1.0, 0.0], [-3.0, 2.0, 1.0], [10.0, -4.0, -1.5]], np.float32)
    fit = MotionFit(ego_T=ego, boxes=np.zeros((0, 7)), box_T=np.zeros((0, 4, 4)), motion_prob=np.zeros(0),
                    kept=np.zeros(0, bool), box_points=np.zeros(0, np.int64), point_box=np.full(3, -1),
                    flow=np.tile(t.astype(np.float32), (3, 1)))
    lab = make_label(pts, fit, "none")
    np.testing.assert_allclose(lab.flow, np.tile(t, (3, 1)), atol=1e-6)
    lab = make_label(pts, fit, "paper", 1)
    aug = augment(fit, "paper", 1)
    want = pts.astype(np.float64) @ aug.ego_T[:3, :3].T + t + aug.noise.ego_trans
    np.testing.assert_allclose(lab.pc2, want, atol=1e-5)


def test_box_rotation_noise_turns_about_the_vertical_axis_through_the_centre(scene):
    pc1, fit = scene
    clean = augment(fit, "none")
    aug = augment(fit, only(box_rot_deg=15.0), 6)
    assert np.abs(aug.noise.box_yaw).max() > np.deg2rad(2.0)
    centres = fit.boxes[:, :3] @ aug.ego_T[:3, :3].T + aug.ego_T[:3, 3]
    for k in range(len(fit.boxes)):
        for lift in (0.0, 1.3, -0.7):
            p = np.append(centres[k] + [0.0, 0.0, lift], 1.0)  # on the vertical axis through c*
            np.testing.assert_allclose(aug.box_local_T[k] @ p, clean.box_local_T[k] @ p, atol=1e-9)
        turn = so3_log(clean.box_local_T[k, :3, :3].T @ aug.box_local_T[k, :3, :3])
        np.testing.assert_allclose(turn, [0.0, 0.0, aug.noise.box_yaw[k]], atol=1e-9)
    lab, ref = generate_labels(pc1, fit, aug), generate_labels(pc1, fit, clean)
    dyn = lab.dynamic
    assert dyn.any()
    # A rotation about the vertical keeps every height; the official "yaw" (a roll) would not.
    np.testing.assert_allclose(lab.pc2[dyn, 2], ref.pc2[dyn, 2], atol=F32_ATOL)
    assert np.abs(lab.pc2[dyn, :2] - ref.pc2[dyn, :2]).max() > 0.05


def test_dynamic_needs_points_and_probability_at_least_j(scene):
    pc1, fit = scene
    K = len(fit.boxes)
    prob = np.linspace(0.5, 1.0, K)
    fit2 = replace(fit, motion_prob=prob, kept=np.ones(K, bool))
    aug = augment(fit2, only(threshold_min=0.8, threshold_max=0.8), 0)
    has = np.bincount(fit.point_box[fit.point_box >= 0], minlength=K) > 0
    np.testing.assert_array_equal(aug.dynamic_boxes, has & (prob >= 0.8))
    lab = generate_labels(pc1, fit2, aug)
    demoted = np.isin(fit.point_box, np.flatnonzero(has & (prob < 0.8)))
    assert demoted.any()
    assert not lab.dynamic[demoted].any() and (lab.box[demoted] == -1).all()
    want = lab.pc1[demoted].astype(np.float64) @ aug.ego_T[:3, :3].T + aug.ego_T[:3, 3]
    np.testing.assert_allclose(lab.pc2[demoted], want, atol=F32_ATOL)
    # A box without points is never dynamic, whatever its probability.
    assert not aug.dynamic_boxes[~has].any() and prob[~has].max() >= 0.8


def test_same_seed_same_label_and_variants_reproducible_alone(scene):
    pc1, fit = scene
    a, b = make_label(pc1, fit, "paper", 9, 3), make_label(pc1, fit, "paper", 9, 3)
    assert np.array_equal(a.pc2, b.pc2, equal_nan=True) and a.threshold == b.threshold
    batch = list(label_variants(pc1, fit, "paper", seed=9, variants=5))
    assert np.array_equal(batch[3].pc2, a.pc2, equal_nan=True)
    assert (batch[3].seed, batch[3].variant) == (9, 3)
    assert len({round(lab.threshold, 12) for lab in batch}) == 5
    other = make_label(pc1, fit, "paper", 10, 3)
    assert not np.allclose(other.pc2, a.pc2, equal_nan=True)
    g1, g2 = variant_rng(9, 3), np.random.SeedSequence(9).spawn(4)[3]
    assert g1.integers(1 << 62) == np.random.default_rng(g2).integers(1 << 62)


def test_rows_subset_matches_the_full_label_including_jitter(scene):
    pc1, fit = scene
    for preset in ("paper", "traditional"):
        aug = augment(fit, preset, 12)
        full = generate_labels(pc1, fit, aug)
        rows = np.random.default_rng(0).choice(len(pc1), 500)
        part = generate_labels(pc1, fit, aug, rows=rows)
        np.testing.assert_array_equal(part.pc2, full.pc2[rows])
        np.testing.assert_array_equal(part.box, full.box[rows])
        np.testing.assert_array_equal(part.rows, rows)


def test_traditional_is_one_global_rotation_plus_bounded_jitter(scene):
    pc1, fit = scene
    cfg = AUGMENT_PRESETS["traditional"]
    aug = augment(fit, cfg, 4)
    lab = generate_labels(pc1, fit, aug)
    assert np.all(aug.noise.ego_trans == 0) and np.all(aug.noise.box_trans == 0) and np.all(aug.noise.box_yaw == 0)
    assert np.linalg.norm(aug.noise.ego_rotvec) > 0
    rigid = generate_labels(pc1, fit, replace(aug, config=replace(cfg, jitter_m=0.0)))
    jitter = (lab.pc2 - rigid.pc2)[lab.valid]
    assert np.abs(jitter).max() <= cfg.jitter_m + 1e-5
    assert np.std(jitter) == pytest.approx(cfg.jitter_m / 3, rel=0.1)
    assert np.array_equal(lab.flow, lab.pc2 - lab.pc1, equal_nan=True)
    rows = np.flatnonzero(lab.box == np.flatnonzero(lab.dynamic_boxes)[0])[:300]
    d0, d1 = pdist(lab.pc1[rows].astype(np.float64)), pdist(lab.pc2[rows].astype(np.float64))
    assert np.abs(d1 - d0).max() > 1e-3  # the jitter makes the motion non-rigid


def _ks(samples: np.ndarray, dist) -> float:
    return stats.kstest(samples, dist.cdf).pvalue


def test_uniform_noise_matches_the_configured_ranges():
    cfg = AUGMENT_PRESETS["paper"]
    rng = np.random.default_rng(123)
    draws = [draw_noise(rng, cfg, 3) for _ in range(3000)]
    rotvec = np.array([d.ego_rotvec for d in draws])
    axis = np.argmax(np.abs(rotvec), axis=1)
    counts = np.bincount(axis, minlength=3)
    assert stats.chisquare(counts).pvalue > 1e-3
    for i, limit in ((0, 1.0), (1, 1.0), (2, 5.0)):
        angles = np.rad2deg(rotvec[axis == i, i])
        assert np.abs(angles).max() <= limit
        assert _ks(angles, stats.uniform(-limit, 2 * limit)) > 1e-3
        assert (np.count_nonzero(rotvec[axis == i], axis=1) <= 1).all()  # one coordinate axis
    ego_t = np.array([d.ego_trans for d in draws])
    box_t = np.concatenate([d.box_trans for d in draws])
    box_yaw = np.rad2deg(np.concatenate([d.box_yaw for d in draws]))
    prob = np.concatenate([d.prob_noise for d in draws])
    J = np.array([d.threshold for d in draws])
    for x, lo, hi in ((ego_t[:, 0], -0.2, 0.2), (ego_t[:, 1], -0.2, 0.2), (ego_t[:, 2], -0.05, 0.05),
                      (box_t[:, 0], -0.5, 0.5), (box_t[:, 1], -0.5, 0.5), (box_t[:, 2], -0.05, 0.05),
                      (box_yaw, -5.0, 5.0), (prob, -0.1, 0.1), (J, 0.7, 0.9)):
        assert x.min() >= lo and x.max() <= hi
        assert _ks(x, stats.uniform(lo, hi - lo)) > 1e-3


def test_gaussian_noise_is_three_sigma_truncated():
    s = standard_draws(np.random.default_rng(5), 20000, "gaussian")
    assert np.abs(s).max() <= 1.0
    assert _ks(s, stats.truncnorm(-3.0, 3.0, scale=1.0 / 3.0)) > 1e-3
    cfg = replace(AUGMENT_PRESETS["paper"], distribution="gaussian")
    box_t = np.concatenate([draw_noise(np.random.default_rng(i), cfg, 50).box_trans for i in range(100)])
    assert np.abs(box_t[:, :2]).max() <= 0.5
    assert np.std(box_t[:, 0]) == pytest.approx(0.5 / 3 * stats.truncnorm(-3, 3).std(), rel=0.05)


def test_sphere_axes_are_uniform_on_the_sphere():
    cfg = replace(AUGMENT_PRESETS["paper"], ego_axis="sphere", ego_rot_deg=10.0)
    rng = np.random.default_rng(8)
    rotvec = np.array([draw_noise(rng, cfg, 0).ego_rotvec for _ in range(3000)])
    angle = np.linalg.norm(rotvec, axis=1)
    assert np.rad2deg(angle).max() <= 10.0
    assert _ks(np.rad2deg(angle), stats.uniform(0.0, 10.0)) > 1e-3
    u = rotvec / angle[:, None]
    # Archimedes: each coordinate of a uniform unit vector is uniform in [-1, 1].
    for i in range(3):
        assert _ks(u[:, i], stats.uniform(-1.0, 2.0)) > 1e-3


def test_config_validates_slider_ranges_with_clear_errors():
    with pytest.raises(ValueError, match="ego_rot_deg"):
        AugmentConfig.from_sliders(ego_rot_deg=12.0)
    with pytest.raises(ValueError, match="box_trans_m"):
        AugmentConfig.from_sliders(box_trans_m=-0.1)
    with pytest.raises(ValueError, match="threshold_max"):
        AugmentConfig(threshold_min=0.9, threshold_max=0.8)
    with pytest.raises(ValueError, match="variants"):
        AugmentConfig(variants=0)
    with pytest.raises(ValueError, match="distribution"):
        AugmentConfig(distribution="laplace")
    with pytest.raises(ValueError, match="prob_noise"):
        AugmentConfig(prob_noise=float("nan"))
    with pytest.raises(ValueError, match="unknown augment config"):
        resolve_augment_config("fancy")
    s = AugmentConfig.from_sliders(ego_rot_deg=10, ego_trans_m=1, box_rot_deg=15, box_trans_m=2, prob_noise=0.3,
                                   threshold=1.0, variants=100)
    assert (s.ego_rot_tilt_deg, s.ego_trans_z_m, s.box_trans_z_m) == pytest.approx((2.0, 0.25, 0.2))
    paper, default = AUGMENT_PRESETS["paper"], AugmentConfig.from_sliders()
    same = ("ego_rot_deg", "ego_rot_tilt_deg", "ego_trans_xy_m", "ego_trans_z_m", "box_rot_deg",
            "box_trans_xy_m", "box_trans_z_m", "prob_noise")
    assert all(getattr(paper, f) == pytest.approx(getattr(default, f)) for f in same)
    assert default.threshold_fixed and default.threshold_min == 0.8
    assert AugmentConfig.from_dict(paper.to_dict()) == paper


@pytest.mark.parametrize("preset", sorted(AUGMENT_PRESETS))
def test_every_preset_runs_on_a_tiny_fit(preset):
    sp = simulate_pair("tiny", seed=2)
    pc1, fit = fit_from_truth(sp, nan_rows=(0,))
    lab = make_label(pc1, fit, preset, 1, rows=np.arange(0, len(pc1), 7))
    assert lab.config_name == preset and np.isfinite(lab.flow[lab.valid]).all()


def test_bad_inputs_raise_value_errors(scene):
    pc1, fit = scene
    aug = augment(fit, "paper", 0)
    with pytest.raises(ValueError, match="rows"):
        generate_labels(pc1[:-1], fit, aug)
    with pytest.raises(ValueError, match="rows must index"):
        generate_labels(pc1, fit, aug, rows=np.array([0, len(pc1)]))
    with pytest.raises(ValueError, match="shape"):
        generate_labels(pc1[:, :2], fit, aug)
    with pytest.raises(ValueError, match="seed"):
        augment(fit, "paper", -1)
    with pytest.raises(ValueError, match="rng"):
        augment(fit, "paper", "zero")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="MotionFit"):
        augment({"ego_T": np.eye(4)}, "paper", 0)  # type: ignore[arg-type]


def test_importing_augment_does_not_import_torch_or_open3d():
    code = ("import sys, sfl_core.augment, sfl_core.quality; "
            "bad = [m for m in ('torch', 'open3d') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.slow
@pytest.mark.realdata
def test_labels_of_a_real_fit(shared_data):
    from sfl_core.io import load_pair
    from sfl_core.pipeline import estimate

    path = shared_data / "av2-api" / "derived" / "7fab2350_315966265259836000_pair.npz"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    pair = load_pair(path)
    fit = estimate(pair, "fast")
    none = make_label(pair, fit, "none")
    np.testing.assert_allclose(none.flow, fit.flow, atol=2e-4, equal_nan=True)
    for seed in range(3):
        aug = augment(fit, "paper", seed)
        lab = generate_labels(pair, fit, aug)
        assert np.array_equal(lab.flow, lab.pc2 - lab.pc1, equal_nan=True)
        assert is_rigid(aug.ego_T, atol=1e-6) and is_rigid(aug.box_T, atol=1e-6)
        static = lab.valid & ~lab.dynamic
        want = lab.pc1[static].astype(np.float64) @ aug.ego_T[:3, :3].T + aug.ego_T[:3, 3]
        np.testing.assert_allclose(lab.pc2[static], want, atol=2e-4)
        for k in np.flatnonzero(aug.dynamic_boxes):
            rows = np.flatnonzero(lab.box == k)[:400]
            d0, d1 = pdist(lab.pc1[rows].astype(np.float64)), pdist(lab.pc2[rows].astype(np.float64))
            np.testing.assert_allclose(d1, d0, atol=1e-4)
        sub = np.flatnonzero(lab.valid)[::50]
        sub_fit = replace(fit, point_box=fit.point_box[sub], flow=fit.flow[sub], ground1=fit.ground1[sub])
        np.testing.assert_allclose(lab.pc2[sub], oracle_label(pair.pc1[sub], sub_fit, aug), atol=2e-4)
