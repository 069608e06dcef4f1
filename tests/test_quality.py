"""Tests for sfl_core.quality: the label-quality report of a fit against the real target scan."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sfl_core.labeller.fit import MotionFit
from sfl_core.quality import QualityReport, label_quality


def make_fit(points: np.ndarray, flow: np.ndarray, point_box: np.ndarray, K: int) -> MotionFit:
    """A fit that only carries a flow and a point-to-box assignment (motions are not used here)."""
    kept = np.zeros(K, bool)
    kept[point_box[point_box >= 0]] = True
    return MotionFit(
        ego_T=np.eye(4), boxes=np.zeros((K, 7)), box_T=np.tile(np.eye(4), (K, 1, 1)), motion_prob=np.ones(K),
        kept=kept, box_points=np.bincount(point_box[point_box >= 0], minlength=K), point_box=point_box,
        flow=flow.astype(np.float32),
    )


def naive_quality(warped, target, rows, cap, outlier):
    """Brute-force reference over all pairs (small clouds only)."""
    d = np.sqrt(((warped[rows, None, :] - target[None, :, :]) ** 2).sum(-1)).min(axis=1)
    d = np.minimum(d, cap)
    return d.mean(), (d > outlier).mean(), d


def test_matches_brute_force_on_a_small_cloud():
    rng = np.random.default_rng(0)
    n, m, K = 300, 250, 3
    src = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
    src[7] = np.nan
    flow = rng.normal(0.0, 0.5, (n, 3)).astype(np.float32)
    flow[7] = np.nan
    tgt = rng.uniform(-5, 5, (m, 3)).astype(np.float32)
    tgt[3] = np.inf
    point_box = rng.integers(-1, 2, n)  # boxes 0 and 1 hold rows, box 2 none
    point_box[7] = -1
    ground = rng.random(n) < 0.2
    fit = make_fit(src, flow, point_box, K)
    rep = label_quality(src, fit, tgt, ground=ground)
    rows = np.flatnonzero(~ground & np.isfinite(src).all(axis=1))
    warped = src.astype(np.float64) + flow
    q, o, d = naive_quality(warped, np.delete(tgt, 3, axis=0).astype(np.float64), rows, 1.0, 0.3)
    assert rep.n_points == len(rows)
    assert rep.quality == pytest.approx(q, abs=1e-9) and rep.outlier_share == pytest.approx(o)
    for k in range(2):
        mine = point_box[rows] == k
        assert rep.box_points[k] == mine.sum()
        assert rep.box_quality[k] == pytest.approx(d[mine].mean(), abs=1e-9)
        assert rep.box_outlier_share[k] == pytest.approx((d[mine] > 0.3).mean())
    assert np.isnan(rep.box_quality[2]) and np.isnan(rep.box_outlier_share[2]) and rep.box_points[2] == 0
    assert 0.0 < rep.outlier_share < 1.0


def test_known_answers_exact_fit_and_a_far_target():
    g = np.arange(8) * 2.0 - 7.0  # a 2 m grid: every other point is at least 2 m away
    src = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3).astype(np.float32)[:500]
    shift = np.array([0.5, -0.2, 0.05], np.float32)
    fit = make_fit(src, np.tile(shift, (500, 1)), np.full(500, -1), 0)
    exact = label_quality(src, fit, src + shift)
    assert exact.quality < 1e-6 and exact.outlier_share == 0.0 and exact.n_boxes == 0
    far = label_quality(src, fit, src + shift + np.float32(50.0))
    assert far.quality == pytest.approx(1.0) and far.outlier_share == 1.0
    # Every row sits 0.4 m from the target: an outlier, but under the 1 m cap.
    near = label_quality(src, fit, src + shift + np.array([0.0, 0.0, 0.4], np.float32))
    assert near.quality == pytest.approx(0.4, abs=1e-5) and near.outlier_share == 1.0
    loose = label_quality(src, fit, src + shift + np.array([0.0, 0.0, 0.4], np.float32), outlier_m=0.5, cap_m=0.2)
    assert loose.quality == pytest.approx(0.2) and loose.outlier_share == 0.0


def test_ground_rows_are_not_scored():
    src = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.float32)
    fit = make_fit(src, np.zeros((3, 3), np.float32), np.full(3, -1), 0)
    tgt = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    all_rows = label_quality(src, fit, tgt)
    assert all_rows.quality == pytest.approx(1.0 / 3.0)
    no_ground = label_quality(src, fit, tgt, ground=np.array([False, False, True]))
    assert no_ground.quality == 0.0 and no_ground.n_points == 2


def test_report_to_dict_is_json_ready():
    src = np.zeros((4, 3), np.float32)
    fit = make_fit(src, np.zeros((4, 3), np.float32), np.array([0, 0, -1, -1]), 2)
    rep = label_quality(src, fit, src)
    assert isinstance(rep, QualityReport)
    d = json.loads(json.dumps(rep.to_dict(), allow_nan=False))
    assert d["box_quality"] == [0.0, None] and d["box_points"] == [2, 0] and d["n_kept"] == 1
    none = label_quality(src, fit, src, ground=np.ones(4, bool)).to_dict()
    assert none["quality"] is None and none["n_points"] == 0


def test_bad_inputs_raise_value_errors():
    src = np.zeros((4, 3), np.float32)
    fit = make_fit(src, np.zeros((4, 3), np.float32), np.full(4, -1), 0)
    with pytest.raises(ValueError, match="same scan"):
        label_quality(src[:3], fit, src)
    with pytest.raises(ValueError, match="target_points"):
        label_quality(src, fit, src[:, :2])
    with pytest.raises(ValueError, match="ground"):
        label_quality(src, fit, src, ground=np.zeros(4, int))
    with pytest.raises(ValueError, match="cap_m"):
        label_quality(src, fit, src, cap_m=0.0)


@pytest.mark.realdata
def test_ground_truth_flow_explains_the_real_av2_target_better_than_zero_flow(shared_data):
    from sfl_core.io import load_pair

    path = shared_data / "av2-api" / "derived" / "7fab2350_315966265259836000_pair.npz"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    pair = load_pair(path)
    n = len(pair.pc1)
    gt = make_fit(pair.pc1, pair.flow, np.full(n, -1), 0)
    zero = make_fit(pair.pc1, np.zeros_like(pair.flow), np.full(n, -1), 0)
    rep_gt = label_quality(pair.pc1, gt, pair.pc2, ground=pair.ground1)
    rep_zero = label_quality(pair.pc1, zero, pair.pc2, ground=pair.ground1)
    assert rep_gt.n_points == int((~pair.ground1).sum())
    assert rep_gt.quality < 0.8 * rep_zero.quality
    assert rep_gt.quality < 0.15 and rep_gt.outlier_share < rep_zero.outlier_share


def test_box_table_reports_each_kept_box_against_the_truth_worst_first():
    from web_helpers import oracle_fit

    from sfl_core.quality import box_table
    from sfl_core.synthetic import simulate_pair

    sim = simulate_pair("benchmark", seed=3)
    pair = sim.pair
    fit = oracle_fit(sim, 0.0)
    # One box's flow made wrong by 0.5 m: it must come first, with that EPE.
    moving = np.flatnonzero(fit.kept)
    bad = int(moving[0])
    flow = fit.flow.copy()
    flow[fit.point_box == bad] += np.float32([0.5, 0.0, 0.0])
    fit = dataclasses.replace(fit, flow=flow)
    rows = box_table(pair.pc1, fit, pair.pc2, ground=pair.ground1, gt_flow=pair.flow, dt=0.1)
    assert [r["box"] for r in rows] and sorted(r["box"] for r in rows) == sorted(moving.tolist())
    assert rows[0]["box"] == bad and abs(rows[0]["epe"] - 0.5) < 1e-3
    assert all(r["epe"] < 1e-4 for r in rows[1:] if r["epe"] is not None)
    for r in rows:
        k = r["box"]
        # The box's rows move, beyond the ego motion, by about its centre's speed (small turns).
        mine = (pair.instances == k) & np.isfinite(pair.flow).all(axis=1)
        if mine.sum() >= 20:  # some objects are out of sight
            rel = (pair.flow - pair.ego_flow)[mine].mean(axis=0)
            assert abs(r["speed_m_per_frame"] - np.hypot(rel[0], rel[1])) < 0.05
        assert abs(r["speed_m_s"] - 10.0 * r["speed_m_per_frame"]) < 1e-9
        assert r["n_points"] == int(((fit.point_box == k) & ~pair.ground1 & np.isfinite(pair.pc1).all(1)).sum())
        assert r["quality"] is None or 0.0 <= r["quality"] <= 1.0
    # Without ground truth: ordered by quality, no EPE, no m/s without dt.
    plain = box_table(pair.pc1, fit, pair.pc2, ground=pair.ground1)
    q = [r["quality"] for r in plain if r["quality"] is not None]
    assert q == sorted(q, reverse=True) and all(r["epe"] is None and r["speed_m_s"] is None for r in plain)


def test_the_tracker_equals_label_quality_and_queries_only_moved_rows():
    from sfl_core.labeller.edit import edit_fit
    from sfl_core.quality import QualityTracker
    from sfl_core.synthetic import simulate_pair
    from web_helpers import oracle_fit

    sim = simulate_pair("tiny", seed=2)
    pair = sim.pair
    fit = oracle_fit(sim, noise_m=0.03)
    tracker = QualityTracker(pair.pc1, pair.pc2, ground=pair.ground1)

    def same(a, b):
        assert a.quality == pytest.approx(b.quality, abs=1e-12) and a.outlier_share == pytest.approx(b.outlier_share)
        assert a.n_points == b.n_points and np.array_equal(a.box_points, b.box_points)
        np.testing.assert_allclose(a.box_quality, b.box_quality, atol=1e-12)

    same(tracker.report(fit), label_quality(pair.pc1, fit, pair.pc2, ground=pair.ground1))
    assert tracker.last_queried == np.isfinite(pair.pc1 + fit.flow).all(axis=1).sum()
    k = int(np.flatnonzero(fit.kept)[0])
    edited = edit_fit(fit, pair.pc1, [{"op": "set_motion", "box": k, "dx": 0.5, "dy": 0.0, "dyaw": 0.0}])
    same(tracker.report(edited), label_quality(pair.pc1, edited, pair.pc2, ground=pair.ground1))
    assert 0 < tracker.last_queried == (edited.point_box == k).sum()  # only the edited box's rows
    same(tracker.report(fit), label_quality(pair.pc1, fit, pair.pc2, ground=pair.ground1))  # and back
    residual = tracker.distances(fit)
    from sfl_core.quality import target_distance

    ok = np.isfinite(residual)
    np.testing.assert_allclose(residual[ok], target_distance((pair.pc1.astype(np.float64) + fit.flow)[ok], pair.pc2), atol=1e-12)
