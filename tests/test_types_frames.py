"""Checked records and frame conventions."""

from __future__ import annotations

import numpy as np
import pytest

from sfl_core.frames import (
    R_LIDAR_CAMERA, apply_row_transforms, apply_transform, camera_to_lidar, lidar_to_camera,
    transform_camera_to_lidar, transform_lidar_to_camera,
)
from sfl_core.types import Scan, ScanPair


def _pts(n: int) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32)


def test_scan_rejects_bad_shapes_and_dtypes():
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        Scan(points=np.zeros((4, 2), np.float32), valid=np.ones(4, bool))
    with pytest.raises(ValueError, match="float32"):
        Scan(points=np.zeros((4, 3), np.float64), valid=np.ones(4, bool))
    with pytest.raises(ValueError, match=r"valid must have shape \(4,\)"):
        Scan(points=np.zeros((4, 3), np.float32), valid=np.ones(5, bool))
    with pytest.raises(ValueError, match="unknown frame"):
        Scan(points=np.zeros((4, 3), np.float32), valid=np.ones(4, bool), frame="world")


def test_scan_keeps_rows_and_masks_invalid():
    pts = _pts(5)
    pts[2, 1] = np.nan
    scan = Scan(points=pts, valid=np.isfinite(pts).all(1))
    assert scan.n_points == 5 and scan.n_invalid == 1
    finite, rows = scan.finite_points()
    assert rows.tolist() == [0, 1, 3, 4]
    np.testing.assert_array_equal(finite, pts[rows])


def test_pair_checks_flow_and_kind():
    pc1, pc2 = _pts(6), _pts(7)
    with pytest.raises(ValueError, match="flow must have 6 rows"):
        ScanPair(pc1=pc1, pc2=pc2, flow=_pts(7), flow_kind="gt")
    with pytest.raises(ValueError, match="no flow is given"):
        ScanPair(pc1=pc1, pc2=pc2, flow_kind="gt")
    with pytest.raises(ValueError, match="say what the flow is"):
        ScanPair(pc1=pc1, pc2=pc2, flow=_pts(6))
    bad_T = np.eye(4)
    bad_T[0, 0] = -1.0
    with pytest.raises(ValueError, match="proper rotation"):
        ScanPair(pc1=pc1, pc2=pc2, ego_T=bad_T)
    pair = ScanPair(pc1=pc1, pc2=pc2, flow=_pts(6), flow_kind="ego-only", ego_T=np.eye(4))
    assert not pair.has_gt and pair.valid1.all() and pair.valid2.shape == (7,)  # ego-only flow is not ground truth
    assert ScanPair(pc1=pc1, pc2=pc2, flow=_pts(6), flow_kind="gt").has_gt


def test_camera_lidar_axes():
    # camera: x right, y down, z forward; lidar: x forward, y left, z up.
    forward_cam, right_cam, down_cam = np.eye(3, dtype=np.float32)[[2, 0, 1]]
    np.testing.assert_allclose(camera_to_lidar(forward_cam[None])[0], [1, 0, 0])
    np.testing.assert_allclose(camera_to_lidar(right_cam[None])[0], [0, -1, 0])
    np.testing.assert_allclose(camera_to_lidar(down_cam[None])[0], [0, 0, -1])
    assert np.isclose(np.linalg.det(R_LIDAR_CAMERA), 1.0)
    p = _pts(10)
    np.testing.assert_allclose(lidar_to_camera(camera_to_lidar(p)), p, atol=1e-6)
    assert camera_to_lidar(p).dtype == np.float32


def test_transform_conversion_commutes_with_points():
    rng = np.random.default_rng(1)
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    ang = 0.3
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K
    T[:3, 3] = [0.5, -1.0, 2.0]
    p_cam = rng.normal(size=(20, 3))
    lhs = camera_to_lidar(apply_transform(T, p_cam))
    rhs = apply_transform(transform_camera_to_lidar(T), camera_to_lidar(p_cam))
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
    np.testing.assert_allclose(transform_lidar_to_camera(transform_camera_to_lidar(T)), T, atol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        apply_transform(np.eye(3), p_cam)


def test_transform_helpers_keep_the_dtype_asked_for_and_the_float64_arithmetic():
    from sfl_core.ops import make_transform, yaw_rotation

    T = make_transform(yaw_rotation(0.7), np.array([1.5, -2.0, 0.25]))
    p = _pts(50)
    full = p.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert apply_transform(T, p).dtype == np.float32
    np.testing.assert_array_equal(apply_transform(T, p), full.astype(np.float32))
    np.testing.assert_array_equal(apply_transform(T, p, dtype=np.float64), full)
    assert apply_transform(T, np.arange(6).reshape(2, 3)).dtype == np.float64
    Ts = np.stack([T, np.eye(4), make_transform(yaw_rotation(-0.2), np.zeros(3))] * 2)
    rows = apply_row_transforms(Ts, p[:6])
    assert rows.dtype == np.float64
    for T_i, p_i, r in zip(Ts, p[:6], rows):
        np.testing.assert_allclose(r, apply_transform(T_i, p_i[None], dtype=np.float64)[0], atol=1e-12)
    with pytest.raises(ValueError, match="transforms"):
        apply_row_transforms(Ts, p[:5])
