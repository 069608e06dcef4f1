"""Coordinate frame conventions and conversions between them.

Two conventions exist in the data sfl reads:

``"lidar"`` (canonical): right-handed, z up, x forward, y left. KITTI velodyne, nuScenes LIDAR_TOP
    and Argoverse 2 ego-frame sweeps are in this frame.
``"camera"``: right-handed, x right, y down, z forward. KITTI camera-0 and the FLOT / HPLFlowNet
    "KITTI_s" stereo scene flow files are in this frame.

sfl works in the lidar frame. A camera-frame input is converted on load only when the user says it
is in the camera frame; there is no guessing. The axis permutation is
``x_lidar = z_cam, y_lidar = -x_cam, z_lidar = -y_cam`` (a proper rotation, det +1).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Frame = Literal["lidar", "camera"]
FRAMES: tuple[Frame, ...] = ("lidar", "camera")

#: Rotation taking camera-frame coordinates (x right, y down, z forward) to lidar-frame ones.
R_LIDAR_CAMERA = np.array(
    [[0.0, 0.0, 1.0],
     [-1.0, 0.0, 0.0],
     [0.0, -1.0, 0.0]],
    dtype=np.float64,
)
R_CAMERA_LIDAR = R_LIDAR_CAMERA.T.copy()


def check_frame(frame: str) -> Frame:
    """Return ``frame`` if it is a known convention, else raise ``ValueError`` naming the choices."""
    if frame not in FRAMES:
        raise ValueError(f"unknown frame {frame!r}; expected one of {', '.join(FRAMES)}")
    return frame  # type: ignore[return-value]


def camera_to_lidar(points: np.ndarray) -> np.ndarray:
    """Convert points or vectors ``(N,3)`` from the camera frame to the lidar frame (same dtype)."""
    pts = np.asarray(points)
    return (pts @ R_LIDAR_CAMERA.T).astype(pts.dtype, copy=False)


def lidar_to_camera(points: np.ndarray) -> np.ndarray:
    """Convert points or vectors ``(N,3)`` from the lidar frame to the camera frame (same dtype)."""
    pts = np.asarray(points)
    return (pts @ R_CAMERA_LIDAR.T).astype(pts.dtype, copy=False)


def transform_camera_to_lidar(T: np.ndarray) -> np.ndarray:
    """Express a (4,4) rigid transform acting on camera-frame points as one acting on lidar-frame points."""
    A = np.eye(4)
    A[:3, :3] = R_LIDAR_CAMERA
    return A @ np.asarray(T, dtype=np.float64) @ np.linalg.inv(A)


def transform_lidar_to_camera(T: np.ndarray) -> np.ndarray:
    """Express a (4,4) rigid transform acting on lidar-frame points as one acting on camera-frame points."""
    A = np.eye(4)
    A[:3, :3] = R_CAMERA_LIDAR
    return A @ np.asarray(T, dtype=np.float64) @ np.linalg.inv(A)


def apply_transform(T: np.ndarray, points: np.ndarray, *, dtype: np.dtype | type | None = None) -> np.ndarray:
    """Apply a (4,4) transform to ``(N,3)`` points with column-vector convention ``p' = R p + t``.

    Computed in float64 and returned in ``dtype``: by default the points' own (float32 stays
    float32, integers give float64); ``dtype=np.float64`` keeps the float64 result of float32
    points.
    """
    pts = np.asarray(points)
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"transform must have shape (4, 4), got {T.shape}")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    out = pts.astype(np.float64, copy=False) @ T[:3, :3].T + T[:3, 3]
    if dtype is None:
        dtype = pts.dtype if np.issubdtype(pts.dtype, np.floating) else np.float64
    return out.astype(dtype, copy=False)


def apply_row_transforms(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Move each row of ``points (M,3)`` by its own transform ``T (M,4,4)``: (M,3) float64."""
    T = np.asarray(T, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if T.shape[1:] != (4, 4) or pts.shape != (len(T), 3):
        raise ValueError(f"need (M, 4, 4) transforms and (M, 3) points, got {T.shape} and {pts.shape}")
    return np.einsum("mij,mj->mi", T[:, :3, :3], pts) + T[:, :3, 3]
