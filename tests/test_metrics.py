"""Tests of sfl_core.metrics: known answers on the thresholds, a per-point reference, the protocol mask."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sfl_core.metrics import evaluation_mask, format_metrics_table, scene_flow_metrics


def naive_metrics(pred, gt, mask=None, dynamic=None, classes=None):
    """Per-point Python loop over the definitions in algorithm-notes section 7 (the oracle)."""
    sums = {"all": [], "dyn": [], "sta": [], "fg_dynamic": [], "fg_static": [], "bg_static": []}
    strict = relax = outl = 0
    n_invalid = 0
    for i in range(len(pred)):
        if mask is not None and not mask[i]:
            continue
        if not all(math.isfinite(v) for v in list(pred[i]) + list(gt[i])):
            n_invalid += 1
            continue
        e = math.sqrt(sum((float(pred[i][k]) - float(gt[i][k])) ** 2 for k in range(3)))
        g = math.sqrt(sum(float(gt[i][k]) ** 2 for k in range(3)))
        r = e / (g + 1e-4)
        sums["all"].append(e)
        strict += (e < 0.05) or (r < 0.05)
        relax += (e < 0.10) or (r < 0.10)
        outl += (e > 0.30) or (r > 0.10)
        if dynamic is not None:
            sums["dyn" if dynamic[i] else "sta"].append(e)
            if classes is not None:
                fg = classes[i] >= 0
                if fg and dynamic[i]:
                    sums["fg_dynamic"].append(e)
                elif fg:
                    sums["fg_static"].append(e)
                elif not dynamic[i]:
                    sums["bg_static"].append(e)
    n = len(sums["all"])

    def mean(v):
        return sum(v) / len(v) if v else math.nan

    out = {
        "epe3d": mean(sums["all"]),
        "acc3d_strict": strict / n if n else math.nan,
        "acc3d_relax": relax / n if n else math.nan,
        "outliers": outl / n if n else math.nan,
        "n": n,
        "n_invalid": n_invalid,
    }
    if dynamic is not None:
        out.update(epe_dynamic=mean(sums["dyn"]), epe_static=mean(sums["sta"]), n_dynamic=len(sums["dyn"]))
        if classes is not None:
            parts = []
            for key in ("fg_dynamic", "fg_static", "bg_static"):
                out[f"epe_{key}"] = mean(sums[key])
                if sums[key]:
                    parts.append(mean(sums[key]))
            out["epe_threeway"] = mean(parts)
    return out


def assert_same(ours: dict, ref: dict) -> None:
    for key, value in ref.items():
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(ours[key]), key
        else:
            assert ours[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


def one_point(err, flow):
    """pred, gt (1,3) with ||gt|| = |flow| along x and the error along y."""
    gt = np.array([[flow, 0.0, 0.0]])
    return gt + np.array([[0.0, err, 0.0]]), gt


def test_perfect_prediction():
    gt = np.random.default_rng(0).normal(size=(50, 3))
    m = scene_flow_metrics(gt.copy(), gt)
    assert m["epe3d"] == 0.0
    assert m["acc3d_strict"] == 1.0 and m["acc3d_relax"] == 1.0 and m["outliers"] == 0.0
    assert m["n"] == 50 and m["n_invalid"] == 0


@pytest.mark.parametrize(
    "err, flow, strict, relax, outlier",
    [
        (0.04, 1.0, 1, 1, 0),   # e < 0.05
        (0.06, 0.5, 0, 1, 1),   # rel 0.12: e < 0.10 relaxes it, rel > 0.10 makes it an outlier
        (0.06, 1.0, 0, 1, 0),   # rel 0.06: neither strict test passes, no outlier test fires
        (0.20, 10.0, 1, 1, 0),  # rel 0.02 rescues a large error on a fast point
        (0.35, 10.0, 1, 1, 1),  # rel 0.035 accurate, yet e > 0.30: accurate and an outlier at once
        (0.08, 0.0, 0, 1, 1),   # zero flow: rel = 800
        (0.0499, 0.0, 1, 1, 1),  # just under the strict EPE bound; rel 499 > 0.10 is an outlier
        (0.0501, 0.0, 0, 1, 1),  # just over it
        (0.0999, 2.0, 1, 1, 0),  # rel 0.04995 < 0.05
        (0.1001, 2.0, 0, 1, 0),  # rel 0.05005: not strict; e > 0.10 but rel < 0.10 relaxes it
        (0.2100, 2.0, 0, 0, 1),  # rel 0.105: fails both, outlier by rel
        (0.0500, 0.0, 0, 1, 1),  # exactly 0.05 is not < 0.05
        (0.1000, 0.0, 0, 0, 1),  # exactly 0.10 is not < 0.10
    ],
)
def test_threshold_known_answers(err, flow, strict, relax, outlier):
    pred, gt = one_point(err, flow)
    m = scene_flow_metrics(pred, gt)
    assert m["epe3d"] == pytest.approx(err, abs=1e-12)
    assert (m["acc3d_strict"], m["acc3d_relax"], m["outliers"]) == (strict, relax, outlier)


def test_outlier_bound_is_strict():
    gt = np.array([[0.0, 0.0, 100.0]])  # rel = 0.003, so only the EPE bound can fire
    at = scene_flow_metrics(gt + np.array([[0.0, 0.3, 0.0]]), gt)
    assert at["epe3d"] == 0.3
    assert at["outliers"] == 0.0
    over = scene_flow_metrics(gt + np.array([[0.0, 0.3001, 0.0]]), gt)
    assert over["outliers"] == 1.0


def test_mixed_known_answer():
    gt = np.array([[1.0, 0, 0], [1.0, 0, 0], [0.5, 0, 0], [0.0, 0, 0]])
    pred = gt + np.array([[0, 0.0, 0], [0, 0.04, 0], [0, 0.06, 0], [0, 0.5, 0]])
    m = scene_flow_metrics(pred, gt)
    assert m["epe3d"] == pytest.approx((0 + 0.04 + 0.06 + 0.5) / 4)
    assert m["acc3d_strict"] == pytest.approx(0.5)
    assert m["acc3d_relax"] == pytest.approx(0.75)
    assert m["outliers"] == pytest.approx(0.5)


def test_matches_per_point_reference_with_splits_and_invalid_rows():
    rng = np.random.default_rng(3)
    n = 200
    gt = rng.normal(scale=0.5, size=(n, 3))
    pred = gt + rng.normal(scale=rng.choice([0.01, 0.05, 0.3], size=(n, 1)), size=(n, 3))
    pred[5] = np.nan
    gt[17, 1] = np.inf
    mask = rng.random(n) < 0.8
    mask[5] = mask[17] = True
    dynamic = rng.random(n) < 0.3
    classes = np.where(rng.random(n) < 0.5, -1, rng.integers(0, 5, n)).astype(np.int32)
    ours = scene_flow_metrics(pred, gt, mask=mask, dynamic=dynamic, classes=classes)
    ref = naive_metrics(pred, gt, mask, dynamic, classes)
    assert ours["n_invalid"] == 2
    assert_same(ours, ref)
    assert ours["n_fg_dynamic"] + ours["n_fg_static"] + ours["n_bg_static"] <= ours["n"]


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 40),
    scale=st.sampled_from([0.001, 0.03, 0.1, 1.0]),
)
def test_matches_reference_property(seed, n, scale):
    rng = np.random.default_rng(seed)
    gt = rng.normal(size=(n, 3)) * rng.choice([0.0, 0.1, 2.0], size=(n, 1))
    pred = gt + rng.normal(scale=scale, size=(n, 3))
    dynamic = rng.random(n) < 0.5
    classes = rng.integers(-1, 3, n)
    assert_same(
        scene_flow_metrics(pred, gt, dynamic=dynamic, classes=classes),
        naive_metrics(pred, gt, None, dynamic, classes),
    )


def test_empty_subsets_give_nan_and_counts():
    gt = np.zeros((4, 3))
    pred = gt + 0.1
    m = scene_flow_metrics(pred, gt, mask=np.zeros(4, bool), dynamic=np.zeros(4, bool))
    assert m["n"] == 0 and math.isnan(m["epe3d"]) and math.isnan(m["acc3d_strict"])
    assert math.isnan(m["epe_dynamic"]) and m["n_dynamic"] == 0

    dynamic = np.array([False, False, True, True])
    classes = np.array([-1, -1, -1, -1])  # all background: only bg_static is non-empty
    pred[:2] = gt[:2] + np.array([0.3, 0.4, 0.0])  # EPE 0.5 on the static ones
    m = scene_flow_metrics(pred, gt, dynamic=dynamic, classes=classes)
    assert math.isnan(m["epe_fg_dynamic"]) and math.isnan(m["epe_fg_static"])
    assert m["epe_bg_static"] == pytest.approx(0.5)
    assert m["epe_threeway"] == pytest.approx(0.5)
    assert m["n_fg_dynamic"] == 0 and m["n_bg_static"] == 2


def test_threeway_is_mean_of_buckets_not_of_points():
    gt = np.zeros((6, 3))
    err = np.array([0.1, 0.1, 0.1, 0.1, 0.4, 1.0])
    pred = gt.copy()
    pred[:, 0] = err
    dynamic = np.array([True, True, True, True, False, False])
    classes = np.array([0, 0, 0, 0, 2, -1])
    m = scene_flow_metrics(pred, gt, dynamic=dynamic, classes=classes)
    assert m["epe_fg_dynamic"] == pytest.approx(0.1)
    assert m["epe_fg_static"] == pytest.approx(0.4)
    assert m["epe_bg_static"] == pytest.approx(1.0)
    assert m["epe_threeway"] == pytest.approx(0.5)
    assert m["epe3d"] == pytest.approx(err.mean())


def test_bad_inputs_raise_value_error():
    a = np.zeros((3, 3))
    with pytest.raises(ValueError, match="gt"):
        scene_flow_metrics(a, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="pred"):
        scene_flow_metrics(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="mask"):
        scene_flow_metrics(a, a, mask=np.ones(3, dtype=np.int64))
    with pytest.raises(ValueError, match="dynamic"):
        scene_flow_metrics(a, a, classes=np.zeros(3, dtype=np.int32))
    with pytest.raises(ValueError, match="classes"):
        scene_flow_metrics(a, a, dynamic=np.ones(3, bool), classes=np.zeros(3))


def test_evaluation_mask_protocol():
    pts = np.array(
        [
            [0.0, 0.0, -1.0],    # kept
            [34.9, -34.9, 5.0],  # kept: only x and y are bounded
            [35.0, 0.0, 0.0],    # |x| = limit is out
            [0.0, -35.1, 0.0],   # out
            [1.0, 1.0, 0.0],     # ground
            [np.nan, 0.0, 0.0],  # not finite
        ],
        dtype=np.float32,
    )
    ground = np.array([False, False, False, False, True, False])
    assert evaluation_mask(pts, ground=ground).tolist() == [True, True, False, False, False, False]
    assert evaluation_mask(pts, ground=None).tolist() == [True, True, False, False, True, False]
    assert evaluation_mask(pts, ground=None, limit=10.0).tolist() == [True, False, False, False, True, False]
    with pytest.raises(ValueError, match="ground"):
        evaluation_mask(pts, ground=np.zeros(5, bool))


def test_format_metrics_table():
    m = scene_flow_metrics(np.zeros((2, 3)), np.full((2, 3), 0.01), dynamic=np.array([True, False]))
    text = format_metrics_table([("zero-flow", m), ("empty", {"epe3d": math.nan})])
    lines = text.split("\n")
    assert len(lines) == 4
    assert len({len(line) for line in lines}) == 1  # fixed columns
    assert lines[0].split()[:3] == ["name", "EPE3D", "AccS"]
    assert lines[2].startswith("zero-flow") and f"{m['epe3d']:.4f}" in lines[2]
    assert lines[3].split()[1] == "nan" and lines[3].split()[2] == "-"
