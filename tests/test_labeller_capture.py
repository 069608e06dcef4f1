"""Moving boxes refitted with each row's capture time (``sfl_core.labeller.capture``): a car
smeared by the lidar's spin is registered as it was at the sweeps' timestamps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sfl_core.frames import apply_transform
from sfl_core.labeller.capture import refit_with_capture_time, undo_smear
from sfl_core.labeller.config import LABELLER_PRESETS, CaptureConfig
from sfl_core.ops.knn import NNIndex
from sfl_core.ops.planar_icp import apply_planar_motion, planar_icp
from sfl_core.ops.so3 import make_transform
from sfl_core.preprocess.normals import estimate_normals

DT = 0.1
EGO = make_transform(np.array([[np.cos(0.01), -np.sin(0.01), 0], [np.sin(0.01), np.cos(0.01), 0], [0, 0, 1]]),
                     np.array([0.5, 0.0, 0.0]))
BOX = np.array([12.0, 4.0, 0.9, 4.4, 1.8, 1.4, 0.0])
TRUE = np.array([0.02, 0.8, 0.1])  # [yaw, tx, ty] over DT about the ego-moved centre: 8 m/s


def _surface(rng, n: int) -> np.ndarray:
    """(n,3) points on the four sides and the roof of BOX, source frame."""
    half = BOX[3:6] / 2
    face = rng.integers(0, 5, n)
    u = rng.uniform(-1, 1, (n, 3)) * half
    axis, sign = np.array([0, 0, 1, 1, 2])[face], np.array([-1, 1, -1, 1, 1])[face]
    u[np.arange(n), axis] = sign * half[axis]
    return u + BOX[:3]


def _seen(at: np.ndarray, time: np.ndarray, c: np.ndarray, *, target: bool) -> np.ndarray:
    """Where rows that were at ``at`` (target frame) at their sweep's timestamp are seen at
    ``time`` into it: the p with ``undo_smear(p) == at``, solved row by row (a 2x2 system)."""
    R = np.array([[np.cos(TRUE[0]), -np.sin(TRUE[0])], [np.sin(TRUE[0]), np.cos(TRUE[0])]])
    t = TRUE[1:]
    a = (time / DT)[:, None, None]
    if target:  # undo(q) = q - ((I - R^T)(q - c) + R^T t) a
        A, rhs = np.eye(2) - a * (np.eye(2) - R.T), at[:, :2] - c[:2] + (time / DT)[:, None] * (R.T @ t)
    else:  # undo(p) = p - ((R - I)(p - c) + t) a
        A, rhs = np.eye(2) - a * (R - np.eye(2)), at[:, :2] - c[:2] + (time / DT)[:, None] * t
    out = at.copy()
    out[:, :2] = np.linalg.solve(A, rhs[..., None])[..., 0] + c[:2]
    return out


def _smeared_pair(seed: int = 0):
    """A car seen front first then back first: the source sees its front half 20 ms into the
    sweep and its back half 80 ms in; the target the other way round (the car crossed the seam)."""
    rng = np.random.default_rng(seed)
    c = apply_transform(EGO, BOX[None, :3], dtype=np.float64)[0]
    s1 = apply_transform(EGO, _surface(rng, 1500), dtype=np.float64)  # at the source's timestamp
    front1 = s1[:, 0] > c[0]
    t1 = np.where(front1, 0.02, 0.08)
    seen1 = _seen(s1, t1, c, target=False)
    s2 = apply_planar_motion(apply_transform(EGO, _surface(rng, 1500), dtype=np.float64), c, TRUE)
    front2 = s2[:, 0] > c[0] + TRUE[1]
    t2 = np.where(front2, 0.08, 0.02)
    seen2 = _seen(s2, t2, c, target=True)
    points1 = apply_transform(np.linalg.inv(EGO), seen1, dtype=np.float64)
    return points1, t1, seen2, t2, c


def test_the_generator_inverts_undo_smear():
    rng = np.random.default_rng(2)
    pts, t, c = rng.normal(size=(30, 3)) * 3, rng.uniform(0, 0.1, 30), np.array([1.0, 2.0, 0.0])
    for target in (False, True):
        np.testing.assert_allclose(undo_smear(_seen(pts, t, c, target=target), t, DT, c, TRUE, target=target), pts,
                                   atol=1e-9)


def test_undo_smear_against_a_naive_loop():
    rng = np.random.default_rng(1)
    pts, t = rng.normal(size=(20, 3)) * 3, rng.uniform(0, 0.1, 20)
    c, m = np.array([1.0, -2.0, 0.5]), np.array([0.1, 0.7, -0.3])
    R = np.array([[np.cos(m[0]), -np.sin(m[0])], [np.sin(m[0]), np.cos(m[0])]])
    want = np.empty_like(pts)
    for i, (p, ti) in enumerate(zip(pts, t)):
        moved = np.r_[R @ (p[:2] - c[:2]) + c[:2] + m[1:], p[2]]
        want[i] = p - (moved - p) * ti / DT
    np.testing.assert_allclose(undo_smear(pts, t, DT, c, m), want, atol=1e-12)
    # A target row undone over the whole interval is the source point the motion maps onto it.
    start = undo_smear(pts, np.full(20, DT), DT, c, m, target=True)
    np.testing.assert_allclose(apply_planar_motion(start, c, m), pts, atol=1e-12)


def test_a_smeared_car_is_registered_at_the_timestamps():
    points1, t1, points2, t2, c = _smeared_pair()
    src = apply_transform(EGO, points1, dtype=np.float64)
    normals = estimate_normals(points2.astype(np.float32), knn=12).astype(np.float64)
    plain = planar_icp(src, NNIndex(points2), normals, centre=c, init=TRUE + [0, 0.1, -0.1],
                       distances=(0.5, 0.25, 0.1))
    assert np.hypot(*(plain - TRUE)[1:]) > 0.05  # the smear biases a registration that ignores time
    motion, refitted = refit_with_capture_time(points1, t1, points2, t2, EGO, DT, BOX[None], (np.arange(len(points1)),),
                                               plain[None], CaptureConfig())
    assert refitted.tolist() == [True]
    assert np.hypot(*(motion[0] - TRUE)[1:]) < 0.01
    assert abs(motion[0, 0] - TRUE[0]) < 0.003


def test_slow_boxes_and_boxes_the_smear_cannot_explain_keep_their_motion():
    points1, t1, points2, t2, _ = _smeared_pair()
    rows = (np.arange(len(points1)),)
    slow = np.array([[0.0, 0.1, 0.05]])  # 1.1 m/s: below min_motion
    motion, refitted = refit_with_capture_time(points1, t1, points2, t2, EGO, DT, BOX[None], rows, slow, CaptureConfig())
    assert not refitted[0] and np.array_equal(motion, slow)
    # Every row seen at the same instant: no smear, so a motion 0.3 m off stays as it is (this
    # step corrects the smear, it is not a second registration).
    same1, same2 = np.full(len(t1), 0.05), np.full(len(t2), 0.05)
    off = (TRUE + [0.0, 0.3, 0.0])[None]
    motion, refitted = refit_with_capture_time(points1, same1, points2, same2, EGO, DT, BOX[None], rows, off,
                                               CaptureConfig())
    assert not refitted[0] and np.array_equal(motion, off)


def test_bad_arguments_are_refused():
    points1, t1, points2, t2, _ = _smeared_pair()
    rows = (np.arange(len(points1)),)
    with pytest.raises(ValueError, match="dt must be positive"):
        refit_with_capture_time(points1, t1, points2, t2, EGO, 0.0, BOX[None], rows, TRUE[None], CaptureConfig())
    with pytest.raises(ValueError, match="one time per row"):
        refit_with_capture_time(points1, t1[:5], points2, t2, EGO, DT, BOX[None], rows, TRUE[None], CaptureConfig())
    with pytest.raises(ValueError, match="must match"):
        refit_with_capture_time(points1, t1, points2, t2, EGO, DT, BOX[None], rows + rows, TRUE[None], CaptureConfig())
    with pytest.raises(ValueError, match="distances positive"):
        CaptureConfig(distances=())
    with pytest.raises(ValueError, match="iterations must be at least 1"):
        CaptureConfig(iterations=0)


def test_the_pipeline_uses_capture_times_when_the_scans_have_them():
    import torch

    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import simulate_pair

    torch.set_num_threads(1)
    pair = simulate_pair("tiny", seed=3).pair
    cfg = dataclasses.replace(LABELLER_PRESETS["fast"], capture=CaptureConfig(min_motion=0.0))
    fit = estimate(pair, cfg)
    assert fit.info["capture"] == {"skipped": "the scans record no per-point capture time"}
    timed = dataclasses.replace(pair, time1=np.zeros(len(pair.pc1), np.float32),
                                time2=np.zeros(len(pair.pc2), np.float32))
    fit = estimate(timed, cfg)
    info = fit.info["capture"]
    assert info["dt_s"] == pytest.approx(pair.timestamps[1] - pair.timestamps[0])
    assert info["boxes"] >= 1 and 0 <= info["refitted"] <= info["boxes"]
    assert "capture" in fit.timings and np.isfinite(fit.flow[pair.valid1]).all()


def test_a_reviewers_fit_motion_uses_the_capture_times_too():
    from types import SimpleNamespace

    from sfl_core.labeller.edit import _fit_motion
    from sfl_core.labeller.flow import box_motion, box_transforms

    points1, t1, points2, t2, _ = _smeared_pair()
    fit = SimpleNamespace(ego_T=EGO)
    boxes, rows = BOX[None], np.ones(len(points1), bool)
    start = box_transforms(EGO, boxes, TRUE[None] + [0.0, 0.1, -0.1])
    errors = {}
    for name, capture in (("plain", None), ("timed", (t1, t2, DT))):
        T = _fit_motion(fit, boxes, points1, rows, 0, start, points2, capture)
        errors[name] = np.hypot(*(box_motion(EGO, BOX, T) - TRUE)[1:])
    assert errors["plain"] > 0.05 and errors["timed"] < 0.01
