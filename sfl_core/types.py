"""Small checked records passed between pipeline steps.

All arrays are numpy. Points are ``(N,3) float32`` in the frame named by ``frame`` (see
:mod:`sfl_core.frames`; ``"lidar"`` = z up is canonical). Rigid transforms are ``(4,4) float64``
with column vectors: ``p' = T[:3,:3] @ p + T[:3,3]``.

Row policy: a :class:`Scan` keeps every row of its file, in file order. Rows whose coordinates are
not finite stay in ``points`` (as read) and are marked ``False`` in ``valid``; nothing is
re-indexed, so per-point outputs (flow, masks) line up row by row with the file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .frames import FRAMES, Frame, apply_transform

FlowKind = Literal["gt", "ego-only", "pseudo", "none"]
FLOW_KINDS: tuple[str, ...] = ("gt", "ego-only", "pseudo", "none")
GT_FLOW_KINDS: tuple[str, ...] = ("gt",)
"""Flow kinds that are ground truth. Ego-only flow (right on the static world only) and someone
else's pseudo-labels also score a fit, but as their own figures ("ego EPE", "pseudo EPE"), never
mixed with ground-truth EPE."""
REFERENCE_FLOW_KINDS: tuple[str, ...] = ("gt", "ego-only", "pseudo")
"""Flow kinds a fit is compared with (each reported under its own name)."""


def _check_points(name: str, arr: np.ndarray | None, n: int | None = None) -> None:
    if arr is None:
        return
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(arr).__name__}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.dtype != np.float32:
        raise ValueError(f"{name} must be float32, got {arr.dtype}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} must have {n} rows, got {arr.shape[0]}")


def _check_vector(name: str, arr: np.ndarray | None, n: int, kinds: str) -> None:
    if arr is None:
        return
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(arr).__name__}")
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if arr.dtype.kind not in kinds:
        raise ValueError(f"{name} has dtype {arr.dtype}, expected kind in {kinds!r}")


def _check_transform(name: str, T: np.ndarray | None) -> None:
    if T is None:
        return
    if not isinstance(T, np.ndarray) or T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) array")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} has non-finite entries")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0.99:
        raise ValueError(f"{name} rotation part is not a proper rotation (orthonormal, det +1)")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]")


@dataclass(frozen=True, eq=False)
class Scan:
    """One LiDAR scan as read from a file.

    points: (N,3) float32, every row of the file in order (non-finite rows kept, see ``valid``).
    valid: (N,) bool, False where a coordinate is NaN or inf.
    intensity: (N,) float32 or None, as stored (KITTI reflectance 0-1, AV2/nuScenes 0-255).
    path: the file it came from ('' for in-memory scans).
    frame: coordinate convention of ``points``.
    timestamp: seconds, when the file or its sequence says (None otherwise).
    ring: (N,) int or None, laser/beam index when the file has one.
    time: (N,) float32 or None, each row's capture time in seconds after ``timestamp`` when the
    file records one (Argoverse 2's ``offset_ns``): a spinning lidar takes tens of milliseconds
    per sweep, and a fast object moves during it.
    notes: human-readable remarks made while reading (e.g. how many rows were masked).
    """

    points: np.ndarray
    valid: np.ndarray
    intensity: np.ndarray | None = None
    path: str = ""
    frame: Frame = "lidar"
    timestamp: float | None = None
    ring: np.ndarray | None = None
    notes: tuple[str, ...] = ()
    time: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check_points("points", self.points)
        n = self.points.shape[0]
        _check_vector("valid", self.valid, n, "b")
        _check_vector("intensity", self.intensity, n, "f")
        _check_vector("ring", self.ring, n, "iu")
        _check_vector("time", self.time, n, "f")
        if self.frame not in FRAMES:
            raise ValueError(f"unknown frame {self.frame!r}")

    @property
    def n_points(self) -> int:
        """Number of rows (valid or not)."""
        return int(self.points.shape[0])

    @property
    def n_invalid(self) -> int:
        """Number of rows masked for non-finite coordinates."""
        return int(self.n_points - np.count_nonzero(self.valid))

    def finite_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(points[valid] (M,3) float32, rows (M,) int64)``: the finite points and their file rows."""
        rows = np.flatnonzero(self.valid)
        return self.points[rows], rows


@dataclass(frozen=True, eq=False)
class ScanPair:
    """Two consecutive scans in the canonical pair schema, with optional ground truth.

    pc1: (N,3) float32, source scan, its own sensor frame (rows as in its file).
    pc2: (M,3) float32, target scan, its own sensor frame.
    valid1 / valid2: (N,) / (M,) bool, finite rows (padding or NaN rows are False).
    flow: (N,3) float32 or None; pc1 + flow lies in pc2's frame (ego motion included).
    ground1 / ground2: (N,) / (M,) bool or None, ground points.
    dynamic: (N,) bool or None, points that move in the world.
    classes: (N,) int32 or None, semantic class id, background = -1.
    ego_T: (4,4) float64 or None, maps scan-1 points into scan-2's frame: p2 = ego_T @ p1.
    flow_kind: what ``flow`` is: real ground truth, ego-motion-only flow, pseudo-labels, or none.
    frame: coordinate convention of every array above.
    name: short human-readable id of the pair.
    source: the files the pair came from.
    intensity1 / intensity2: optional (N,) / (M,) float32.
    timestamps: optional (t1, t2) seconds.
    time1 / time2: optional (N,) / (M,) float32, each row's capture time in seconds after its
    scan's timestamp (see :attr:`Scan.time`).
    instances: (N,) int32 or None, object instance id, -1 = none.
    notes: remarks made while reading.
    """

    pc1: np.ndarray
    pc2: np.ndarray
    valid1: np.ndarray | None = None
    valid2: np.ndarray | None = None
    flow: np.ndarray | None = None
    ground1: np.ndarray | None = None
    ground2: np.ndarray | None = None
    dynamic: np.ndarray | None = None
    classes: np.ndarray | None = None
    ego_T: np.ndarray | None = None
    flow_kind: FlowKind = "none"
    frame: Frame = "lidar"
    name: str = ""
    source: tuple[str, ...] = ()
    intensity1: np.ndarray | None = None
    intensity2: np.ndarray | None = None
    timestamps: tuple[float, float] | None = None
    instances: np.ndarray | None = None
    notes: tuple[str, ...] = field(default=())
    time1: np.ndarray | None = None
    time2: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check_points("pc1", self.pc1)
        _check_points("pc2", self.pc2)
        n, m = self.pc1.shape[0], self.pc2.shape[0]
        if self.valid1 is None:
            object.__setattr__(self, "valid1", np.isfinite(self.pc1).all(axis=1))
        if self.valid2 is None:
            object.__setattr__(self, "valid2", np.isfinite(self.pc2).all(axis=1))
        _check_vector("valid1", self.valid1, n, "b")
        _check_vector("valid2", self.valid2, m, "b")
        _check_points("flow", self.flow, n)
        _check_vector("ground1", self.ground1, n, "b")
        _check_vector("ground2", self.ground2, m, "b")
        _check_vector("dynamic", self.dynamic, n, "b")
        _check_vector("classes", self.classes, n, "iu")
        _check_vector("instances", self.instances, n, "iu")
        _check_vector("intensity1", self.intensity1, n, "f")
        _check_vector("intensity2", self.intensity2, m, "f")
        _check_vector("time1", self.time1, n, "f")
        _check_vector("time2", self.time2, m, "f")
        _check_transform("ego_T", self.ego_T)
        if self.flow_kind not in FLOW_KINDS:
            raise ValueError(f"unknown flow_kind {self.flow_kind!r}; expected one of {FLOW_KINDS}")
        if self.flow is None and self.flow_kind != "none":
            raise ValueError(f"flow_kind is {self.flow_kind!r} but no flow is given")
        if self.flow is not None and self.flow_kind == "none":
            raise ValueError("flow is given but flow_kind is 'none'; say what the flow is")
        if self.frame not in FRAMES:
            raise ValueError(f"unknown frame {self.frame!r}")

    @property
    def has_gt(self) -> bool:
        """True when ``flow`` is real ground truth (not ego-only flow, not pseudo-labels)."""
        return self.flow is not None and self.flow_kind in GT_FLOW_KINDS

    @property
    def ego_flow(self) -> np.ndarray | None:
        """(N,3) float64 flow of every source row under the pair's ego motion alone
        (``ego_T @ p - p``, NaN on non-finite rows), or None when ``ego_T`` is unknown: what the
        Argoverse 2 challenge subtracts to score ego-compensated flow."""
        if self.ego_T is None:
            return None
        return apply_transform(self.ego_T, self.pc1, dtype=np.float64) - self.pc1

    @staticmethod
    def from_scans(scan1: Scan, scan2: Scan, *, name: str = "", **kwargs) -> "ScanPair":
        """Build a pair (no ground truth unless given in ``kwargs``) from two scans of one frame convention."""
        if scan1.frame != scan2.frame:
            raise ValueError(f"scans are in different frames ({scan1.frame} vs {scan2.frame})")
        ts = None
        if scan1.timestamp is not None and scan2.timestamp is not None:
            ts = (scan1.timestamp, scan2.timestamp)
        return ScanPair(
            pc1=scan1.points, pc2=scan2.points, valid1=scan1.valid, valid2=scan2.valid,
            frame=scan1.frame, name=name, source=tuple(p for p in (scan1.path, scan2.path) if p),
            intensity1=scan1.intensity, intensity2=scan2.intensity, timestamps=ts,
            time1=scan1.time, time2=scan2.time, notes=scan1.notes + scan2.notes, **kwargs,
        )
