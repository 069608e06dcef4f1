"""The Argoverse 2 challenge metric against the official evaluator (PyPI ``bucketed-scene-flow-eval``)
on the same arrays: random frames with every class and speed bucket, and a real pair with a peer's flow."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sfl_core.metrics import (
    AV2_CATEGORIES,
    META_CLASSES,
    SPEED_EDGES,
    BucketTable,
    bucketed_epe,
    challenge_metrics,
    evaluation_mask,
    mean_dynamic,
    meta_class_index,
    summarise,
    threeway_scores,
    threeway_table,
)
from sfl_core.metrics.classes import from_av2_label_ids

official = pytest.importorskip("bucketed_scene_flow_eval.eval.bucketed_epe",
                               reason="the official evaluator (bucketed-scene-flow-eval) is not installed")


def official_scores(frames, tmp_path, *, threeway: bool = False) -> dict[str, tuple[float, float]]:
    """Run the official evaluator on ``frames`` = [(points, classes, gt, pred)] (ego-compensated
    flows, rows already filtered to non-ground; the evaluator applies the 35 m box itself)."""
    from bucketed_scene_flow_eval.datasets.argoverse2.argoverse_scene_flow import CATEGORY_MAP
    from bucketed_scene_flow_eval.datasets.argoverse2.av2_metacategories import (
        BUCKETED_METACATAGORIES,
        THREEWAY_EPE_METACATAGORIES,
    )
    from bucketed_scene_flow_eval.datastructures import PointCloud
    from bucketed_scene_flow_eval.eval.threeway_epe import ThreeWayEPEEvaluator

    if threeway:
        ev = ThreeWayEPEEvaluator(class_id_to_name=CATEGORY_MAP, meta_class_lookup=THREEWAY_EPE_METACATAGORIES,
                                  output_path=tmp_path / "threeway")
    else:
        ev = official.BucketedEPEEvaluator(class_id_to_name=CATEGORY_MAP, meta_class_lookup=BUCKETED_METACATAGORIES,
                                           output_path=tmp_path / "bucketed")
    for points, classes, gt, pred in frames:
        ev.eval_frame_results.append(official.BucketedEvalFrameResult(
            PointCloud(points.astype(np.float64)), classes.astype(np.int64), gt, pred,
            class_id_to_name=CATEGORY_MAP, max_speed_thresholds=ev.speed_thresholds))
    return ev.compute_results(save_results=False)


def random_frame(rng, n=4000):
    """Points up to 50 m away (some outside the box), every class id, speeds over every bucket
    (some exactly on a bucket edge), an ego motion, and a prediction with errors."""
    pts = rng.uniform(-50, 50, (n, 3)).astype(np.float32)
    classes = rng.integers(-1, 30, n)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    speed = np.where(rng.random(n) < 0.1, SPEED_EDGES[rng.integers(0, 51, n)], rng.uniform(0, 2.5, n))
    speed[classes == -1] *= rng.random(int((classes == -1).sum())) < 0.05  # background mostly static
    obj = direction * speed[:, None]
    yaw = rng.uniform(-0.05, 0.05)
    ego_T = np.eye(4)
    ego_T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    ego_T[:3, 3] = rng.uniform(-1.5, 1.5, 3)
    ego = pts.astype(np.float64) @ ego_T[:3, :3].T + ego_T[:3, 3] - pts
    gt = (ego + obj).astype(np.float32)
    pred = (gt + rng.normal(0, 0.08, (n, 3)) * (rng.random((n, 1)) < 0.7)).astype(np.float32)
    still = rng.random(n) < 0.1
    pred[still] = ego[still]  # some rows predicted not to move at all
    ground = rng.random(n) < 0.2
    return pts, classes, gt, pred, ego.astype(np.float32), ground


def compensated(pts, classes, gt, pred, ego, ground):
    """The official evaluator's inputs for one frame: non-ground rows, ego flow subtracted."""
    keep = ~ground
    return pts[keep], classes[keep], gt[keep].astype(np.float64) - ego[keep], pred[keep].astype(np.float64) - ego[keep]


def test_bucketed_epe_and_mean_dynamic_match_the_official_evaluator(tmp_path):
    rng = np.random.default_rng(7)
    frames = [random_frame(rng, n) for n in (4000, 2500, 6000)]
    table = BucketTable.empty()
    for pts, classes, gt, pred, ego, ground in frames:
        table = table + bucketed_epe(pred, gt, classes, ego_flow=ego, mask=evaluation_mask(pts, ground=ground))
    ref = official_scores([compensated(*f) for f in frames], tmp_path)
    ours = table.scores()
    assert set(ref) == set(META_CLASSES) == set(ours)
    for name, (static, dynamic) in ref.items():
        assert ours[name][0] == pytest.approx(static, abs=1e-9, nan_ok=True), name
        assert ours[name][1] == pytest.approx(dynamic, abs=1e-9, nan_ok=True), name
    assert all(math.isfinite(ours[m][1]) for m in ("CAR", "PEDESTRIAN", "WHEELED_VRU", "OTHER_VEHICLES"))
    assert mean_dynamic(table) == pytest.approx(np.mean([ref[m][1] for m in ("CAR", "OTHER_VEHICLES", "PEDESTRIAN",
                                                                             "WHEELED_VRU")]), abs=1e-9)


def test_threeway_epe_matches_the_official_evaluator(tmp_path):
    rng = np.random.default_rng(3)
    frames = [random_frame(rng, n) for n in (3000, 5000)]
    table = None
    for pts, classes, gt, pred, ego, ground in frames:
        t = threeway_table(pred, gt, classes, ego_flow=ego, mask=evaluation_mask(pts, ground=ground))
        table = t if table is None else table + t
    ref = official_scores([compensated(*f) for f in frames], tmp_path, threeway=True)
    ours = threeway_scores(table)
    assert ours["fd"] == pytest.approx(ref["FOREGROUND"][1], abs=1e-9)
    assert ours["fs"] == pytest.approx(ref["FOREGROUND"][0], abs=1e-9)
    assert ours["bs"] == pytest.approx(ref["BACKGROUND"][0], abs=1e-9)
    assert ours["mean"] == pytest.approx((ours["fd"] + ours["fs"] + ours["bs"]) / 3)


def test_a_real_pair_and_a_peer_flow_score_as_the_official_evaluator_says(shared_data, tmp_path):
    """ICP-Flow's own estimate on its demo pair: the figures the labeller issue quotes (mDyn 0.353,
    CAR 0.082, PEDESTRIAN 0.894, OTHER_VEHICLES 0.084), from both implementations."""
    from sfl_core.io import load_pair, load_peer_flow

    path = shared_data / "icp-flow" / "demo.npz"
    pair, peer = load_pair(path), load_peer_flow(path)
    ego = (pair.pc1.astype(np.float64) @ pair.ego_T[:3, :3].T + pair.ego_T[:3, 3] - pair.pc1).astype(np.float32)
    mask = evaluation_mask(pair.pc1, ground=pair.ground1) & pair.valid1
    report = challenge_metrics(peer, pair.flow, pair.classes, ego_flow=ego, mask=mask)
    rows = pair.valid1 & ~pair.ground1 & np.isfinite(peer).all(axis=1)
    ref = official_scores([(pair.pc1[rows], pair.classes[rows], pair.flow[rows].astype(np.float64) - ego[rows],
                            peer[rows].astype(np.float64) - ego[rows])], tmp_path)
    for name, (static, dynamic) in ref.items():
        assert report["classes"][name]["dynamic"] == pytest.approx(dynamic, abs=1e-9, nan_ok=True)
        assert report["classes"][name]["static"] == pytest.approx(static, abs=1e-9, nan_ok=True)
    assert report["mdyn"] == pytest.approx(0.353, abs=5e-4)
    assert report["classes"]["CAR"]["dynamic"] == pytest.approx(0.082, abs=5e-4)
    assert report["classes"]["PEDESTRIAN"]["dynamic"] == pytest.approx(0.894, abs=5e-4)
    assert report["classes"]["OTHER_VEHICLES"]["dynamic"] == pytest.approx(0.084, abs=5e-4)


def test_tables_pool_frames_by_points_and_round_trip_through_json():
    rng = np.random.default_rng(1)
    a, b = random_frame(rng, 1500), random_frame(rng, 800)
    ta = bucketed_epe(a[3], a[2], a[1], ego_flow=a[4])
    tb = bucketed_epe(b[3], b[2], b[1], ego_flow=b[4])
    both = bucketed_epe(np.vstack([a[3], b[3]]), np.vstack([a[2], b[2]]), np.concatenate([a[1], b[1]]),
                        ego_flow=np.vstack([a[4], b[4]]))
    pooled = ta + tb
    np.testing.assert_array_equal(pooled.count, both.count)
    np.testing.assert_allclose(pooled.epe, both.epe, rtol=1e-12)
    back = BucketTable.from_dict(pooled.to_dict())
    np.testing.assert_array_equal(back.count, pooled.count)
    np.testing.assert_allclose(back.speed, pooled.speed, rtol=1e-15)
    t3 = threeway_table(a[3], a[2], a[1], ego_flow=a[4])
    report = summarise(pooled, t3)
    assert report["mdyn"] == pytest.approx(mean_dynamic(pooled))
    assert BucketTable.from_dict(report["buckets"]).count.sum() == pooled.count.sum()


def test_zero_motion_scores_one_and_perfect_flow_zero():
    rng = np.random.default_rng(2)
    pts, classes, gt, _, ego, _ = random_frame(rng, 3000)
    assert mean_dynamic(bucketed_epe(ego, gt, classes, ego_flow=ego)) == pytest.approx(1.0)
    perfect = bucketed_epe(gt, gt, classes, ego_flow=ego)
    assert mean_dynamic(perfect) == pytest.approx(0.0, abs=1e-6)


def test_class_ids_meta_classes_and_the_av2_label_convention():
    assert AV2_CATEGORIES[-1] == "BACKGROUND" and AV2_CATEGORIES[18] == "REGULAR_VEHICLE"
    ids = np.array([-1, 18, 16, 3, 24, 20, 0, 99, -7])
    names = ["BACKGROUND", "CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU"]
    assert [names[i] if i >= 0 else None for i in meta_class_index(ids)] == [
        "BACKGROUND", "CAR", "PEDESTRIAN", "WHEELED_VRU", "OTHER_VEHICLES", None, None, None, None]
    # Argoverse 2's label files count from 1 with 0 for none: 19 is REGULAR_VEHICLE there.
    np.testing.assert_array_equal(from_av2_label_ids(np.array([0, 19, 17])), [-1, 18, 16])
    with pytest.raises(ValueError, match="integer array"):
        meta_class_index(np.array([0.5]))
