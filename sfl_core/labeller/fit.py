"""The result of fitting motions to one pair: :class:`MotionFit`, and its versioned file format.

Conventions (column vectors, metres, source frame, see the README):

- ``ego_T (4,4)`` maps source points into the target scan's frame: ``p_tgt = ego_T @ p_src``.
- ``boxes (K,7) = [cx, cy, cz, l, w, h, yaw]`` in the source frame (l along the heading, yaw 0 =
  +x, counter-clockwise about +z).
- ``box_T (K,4,4)`` is the COMPOSED transform applied to the points of box k: the ego motion, then
  the box's own rigid motion about its (ego-moved) centre. Their flow is ``box_T[k] @ p - p``.
- ``motion_prob (K,)`` is P_M; ``kept (K,)`` says whether box k moves its points in ``flow``
  (P_M above the keep threshold, enough points, survived the bird's-eye-view overlap filter).
- ``point_box (N,)`` is, for every row of the source file, the kept box that moves it (-1 = ego
  only); ``flow (N,3)`` float32 row-aligned with the source file (NaN for non-finite rows);
  ``dynamic (N,)`` = ``point_box >= 0``.
- ``ground1 (N,)`` bool, optional: the source rows the labeller took as ground (its own ground
  fit, over every row of the source file); None for fits made elsewhere or stored without it.

``info`` (JSON) holds what the run found besides the arrays; ``info["ego"]`` says where the ego
motion came from: ``mode`` used (``estimate``, ``poses``, ``poses-init``), the ``requested`` one,
a ``note`` when they differ, the pose ego motion ``pose_T`` (4x4 nested list or None) and the
final ego motion's disagreement with it, ``dt_m`` (metres) and ``drot_deg`` (degrees), None
without a pose (see :func:`sfl_core.labeller.ego.ego_disagreement`). Fits made before it have
no ``ego`` entry.

File format: one ``.npz`` holding the arrays plus a JSON string ``meta`` (format version, config,
loss history, timings); :func:`save_fit` writes the config again as a ``.json`` file beside it for
people to read. Loading checks the version. ``ground1`` is stored as the array ``ground1`` when the
fit has it; files without it load with ``ground1=None`` (same format version: the array is optional).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io.npz import read_npz

FIT_FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class MotionFit:
    """Boxes, motions and per-point flow estimated for one pair (see the module docstring)."""

    ego_T: np.ndarray
    boxes: np.ndarray
    box_T: np.ndarray
    motion_prob: np.ndarray
    kept: np.ndarray
    box_points: np.ndarray
    point_box: np.ndarray
    flow: np.ndarray
    loss_history: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    timings: dict[str, float] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    ground1: np.ndarray | None = None

    def __post_init__(self) -> None:
        K = self.boxes.shape[0] if self.boxes.ndim == 2 else -1
        if self.ego_T.shape != (4, 4):
            raise ValueError(f"ego_T must be (4, 4), got {self.ego_T.shape}")
        if self.boxes.ndim != 2 or self.boxes.shape[1] != 7:
            raise ValueError(f"boxes must be (K, 7), got {self.boxes.shape}")
        for name, shape in (("box_T", (K, 4, 4)), ("motion_prob", (K,)), ("kept", (K,)), ("box_points", (K,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")
        n = self.flow.shape[0]
        if self.flow.ndim != 2 or self.flow.shape[1] != 3 or self.flow.dtype != np.float32:
            raise ValueError(f"flow must be (N, 3) float32, got {self.flow.shape} {self.flow.dtype}")
        if self.point_box.shape != (n,):
            raise ValueError(f"point_box must have shape ({n},), got {self.point_box.shape}")
        if self.ground1 is not None and (self.ground1.shape != (n,) or self.ground1.dtype != np.bool_):
            raise ValueError(f"ground1 must be ({n},) bool, got {self.ground1.shape} {self.ground1.dtype}")
        if self.kept.dtype != np.bool_:
            raise ValueError("kept must be bool")
        if n and self.point_box.max(initial=-1) >= K:
            raise ValueError("point_box refers to a box index out of range")
        if n and np.any(self.point_box >= 0) and not np.all(self.kept[self.point_box[self.point_box >= 0]]):
            raise ValueError("point_box assigns points to boxes that are not kept")

    @property
    def dynamic(self) -> np.ndarray:
        """(N,) bool: rows moved by a kept box rather than by the ego motion alone."""
        return self.point_box >= 0

    @property
    def n_kept(self) -> int:
        """Number of kept boxes."""
        return int(self.kept.sum())

    @property
    def final_loss(self) -> float:
        """Last value of the loss history (NaN when empty)."""
        return float(self.loss_history[-1]) if len(self.loss_history) else float("nan")


def save_fit(path: str | Path, fit: MotionFit) -> Path:
    """Write ``fit`` to ``path`` (``.npz``) and its config to the ``.json`` beside it; returns the npz path."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    meta = {
        "format": "sfl.MotionFit", "version": FIT_FORMAT_VERSION,
        "timings": fit.timings, "config": fit.config, "info": fit.info,
    }
    optional = {} if fit.ground1 is None else {"ground1": fit.ground1}
    np.savez_compressed(
        path, ego_T=fit.ego_T, boxes=fit.boxes, box_T=fit.box_T, motion_prob=fit.motion_prob,
        kept=fit.kept, box_points=fit.box_points, point_box=fit.point_box, flow=fit.flow,
        dynamic=fit.dynamic, loss_history=fit.loss_history, meta=np.array(json.dumps(meta)), **optional,
    )
    path.with_suffix(".json").write_text(json.dumps(fit.config, indent=2, sort_keys=True))
    return path


def load_fit(path: str | Path) -> MotionFit:
    """Read a fit written by :func:`save_fit`; ``ValueError`` naming the file when it is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such fit file")
    arrays = dict(read_npz(path))
    if "meta" not in arrays:
        raise ValueError(f"{path}: not an sfl motion fit (no 'meta' entry)")
    meta = json.loads(str(arrays.pop("meta")))
    if meta.get("format") != "sfl.MotionFit":
        raise ValueError(f"{path}: not an sfl motion fit (format {meta.get('format')!r})")
    if meta.get("version") != FIT_FORMAT_VERSION:
        raise ValueError(f"{path}: fit format version {meta.get('version')} is not supported "
                         f"(this sfl reads version {FIT_FORMAT_VERSION})")
    arrays.pop("dynamic", None)
    try:
        return MotionFit(**arrays, timings=meta.get("timings", {}), config=meta.get("config", {}),
                         info=meta.get("info", {}))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: inconsistent motion fit ({exc})") from None
