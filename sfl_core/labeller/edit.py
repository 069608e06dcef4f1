"""A reviewer's corrections of a fit: move, turn or resize a box, add one, set its motion, make it
static or dynamic, delete it, re-fit its motion.

Each operation is a dict with an ``op`` and the ``box`` it acts on (an index into ``fit.boxes``;
a box added by ``add_box`` gets the next index):

- ``{"op": "set_motion", "box": k, "dx": m, "dy": m, "dyaw": rad}``: the box moves by this planar
  motion per frame relative to the ego motion (x-y in the target frame, the turn about the box's
  ego-moved centre: the labeller's own box motion, :func:`~sfl_core.labeller.flow.box_transforms`);
  a box that did not move its rows starts to.
- ``{"op": "set_static", "box": k}``: its rows move with the ego motion only; the box stays in the
  fit, not kept.
- ``{"op": "set_dynamic", "box": k}``: the box moves its rows with its fitted motion; its rows are
  the finite non-ground source rows inside it that no other kept box moves.
- ``{"op": "delete", "box": k}``: as ``set_static``, and its motion probability drops to 0.
- ``{"op": "set_box", "box": k, "x", "y", "z", "length", "width", "height", "yaw"}`` (any subset;
  metres and radians, source frame): the box's place, size or heading; its motion relative to the
  ego motion (dx, dy, dyaw) is kept. A moving box moves the rows inside its new outline (finite,
  not ground, not moved by another box); rows it leaves move with the ego motion.
- ``{"op": "add_box", "template": t, "x", "y"}`` (optional ``z``, ``yaw``, ``length``, ``width``,
  ``height``): a new box sized from the class template ``t`` (:data:`BOX_TEMPLATES`), standing
  on the ground under (x, y) unless ``z`` (its centre) is given, moving with no motion of its own
  until one is set or fitted; motion probability 1, kept.
- ``{"op": "fit_motion", "box": k}``: the box's motion re-fitted to the target scan by robust
  point-to-plane ICP over a planar motion (the movers pass's registration: from its current
  motion, from no motion and from a coarse grid); the box (position, size) is the reviewer's.
  Needs the target scan.
- ``{"op": "refit_around", "box": k, "radius": m}`` (radius optional, :data:`REFIT_RADIUS`): the
  labeller's movers pass run again within ``radius`` of the box (x-y), every box an edit named or
  added held as the reviewer left it (:mod:`sfl_core.labeller.refit`): movers it missed there are
  added, automatic boxes there may be replaced. Needs the target scan.

Every box an operation names or adds is listed in the result's ``info["user_boxes"]``.

Operations apply in order; the rows an edit touched (those that changed box, or whose box's motion
changed) then get their flow recomputed as the labeller computes it, and every other row keeps
the fit's own.
"""

from __future__ import annotations

import math

import numpy as np

from ..ops.boxes import points_in_boxes
from .fit import MotionFit
from .flow import box_motion, box_transforms, rigid_flow

EDIT_OPS: tuple[str, ...] = ("set_motion", "set_box", "add_box", "set_static", "set_dynamic", "delete", "fit_motion",
                             "refit_around")
REFIT_RADIUS = 8.0
"""Radius (m) ``refit_around`` searches when the operation does not say."""
BOX_TEMPLATES: dict[str, tuple[float, float, float]] = {
    "pedestrian": (0.8, 0.8, 1.8), "cyclist": (1.9, 0.8, 1.7), "car": (4.6, 1.9, 1.6), "truck": (8.0, 2.6, 3.4),
}
"""Length, width, height (m) of a box added around a missed object of each class."""
MAX_BOX_SIZE = 30.0
"""The longest side (m) an edited or added box may have."""
_BOX_KEYS = ("x", "y", "z", "length", "width", "height", "yaw")
FIT_ROWS = 3000
"""Most of a box's rows ``fit_motion`` registers (an even sample of them beyond that)."""


def _box(op: dict, n_boxes: int) -> int:
    k = op.get("box")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= int(k) < n_boxes:
        raise ValueError(f"edit {op!r} names box {k!r}; the fit has boxes 0 to {n_boxes - 1}")
    return int(k)


def _number(op: dict, key: str) -> float:
    v = op.get(key, 0.0)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"edit {op!r}: {key} must be a finite number")
    return float(v)


def _size(op: dict, key: str) -> float:
    v = _number(op, key)
    if not 0.05 <= v <= MAX_BOX_SIZE:
        raise ValueError(f"edit {op!r}: {key} must be between 0.05 and {MAX_BOX_SIZE:g} m, got {v:g}")
    return v


def _ground_height(pts: np.ndarray, ground: np.ndarray, finite: np.ndarray, x: float, y: float) -> float:
    """Height of the ground under (x, y): the median of the ground rows within 3 m (else of the
    lowest rows within 5 m, else 0)."""
    d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
    near = finite & ground & (d < 3.0)
    if np.count_nonzero(near) >= 3:
        return float(np.median(pts[near, 2]))
    near = finite & (d < 5.0)
    return float(np.percentile(pts[near, 2], 5)) if np.count_nonzero(near) >= 3 else 0.0


def _fit_motion(fit, boxes, pts, rows, k, box_T, target, capture=None, reach: float = 3.0) -> np.ndarray:
    """Re-fit box ``k``'s planar motion to ``target (M,3)`` from its rows ``pts[rows]``: the
    movers pass's registration (from the current motion, no motion and a coarse grid, robust
    point-to-plane ICP, the slide along the long side), the box held; then, with ``capture``
    (``(time1, time2, dt)`` of :func:`~sfl_core.labeller.capture.capture_times`), refitted with
    the rows' capture times as the labeller's capture step does."""
    from ..frames import apply_transform
    from ..ops.knn import NNIndex
    from ..preprocess.normals import estimate_normals
    from .capture import refit_with_capture_time, smear_cost
    from .config import CaptureConfig, MoversConfig
    from .movers import _register

    box = boxes[k].astype(np.float64)
    centre = apply_transform(fit.ego_T, box[None, :3], dtype=np.float64)[0]
    tgt = np.asarray(target, dtype=np.float64)
    on = np.isfinite(tgt).all(axis=1)
    on[on] = ((np.hypot(tgt[on, 0] - centre[0], tgt[on, 1] - centre[1]) < 0.5 * np.hypot(box[3], box[4]) + reach)
              & (tgt[on, 2] > centre[2] - 0.5 * box[5] + 0.15))  # not the road under it
    near = tgt[on]
    if len(near) < 10 or int(np.count_nonzero(rows)) < 3:
        raise ValueError(f"box {k} has too few rows or target rows near it to fit a motion")
    index = NNIndex(near)
    normals = estimate_normals(near.astype(np.float32), knn=12).astype(np.float64)
    current = box_motion(fit.ego_T, box, box_T[k])
    src = pts[rows].astype(np.float64)
    if len(src) > FIT_ROWS:  # a big object's motion is as well determined by an even sample of its rows
        src = src[np.linspace(0, len(src) - 1, FIT_ROWS).astype(np.int64)]
    reg = _register(src, box, fit.ego_T, index, normals, current[1:], current, MoversConfig(), np.random.default_rng(0))
    if reg is None:  # the ego motion explains the rows already: keep what the reviewer set
        return box_T[k]
    best = reg.best
    if capture is not None:
        # From the registration's motion and from the box's current one (the labeller's own
        # refit, or the reviewer's): the smear can send the registration into another basin.
        time1, time2, dt = capture
        t2, idx, cfg = np.asarray(time2)[on], np.flatnonzero(rows), CaptureConfig()
        tries = [refit_with_capture_time(pts, time1, near, t2, fit.ego_T, dt, box[None], (idx,), m[None], cfg)[0][0]
                 for m in (best, current)]
        best = min(tries, key=lambda m: smear_cost(pts, time1, near, t2, fit.ego_T, dt, box, idx, m, tau=cfg.tau))
    return box_transforms(fit.ego_T, boxes[k:k + 1], best[None])[0]


def edit_fit(fit: MotionFit, points: np.ndarray, ops: list[dict], *, target: np.ndarray | None = None,
             capture: tuple[np.ndarray, np.ndarray, float] | None = None) -> MotionFit:
    """``fit`` with the operations ``ops`` (module docstring) applied, flow recomputed.

    points: (N,3) the source scan (every row, its sensor frame), as the fit was made on. target:
    (M,3) the target scan (its sensor frame), needed by ``fit_motion`` only. capture: the pair's
    ``(time1 (N,), time2 (M,), dt)`` when its scans record each row's capture time
    (:func:`~sfl_core.labeller.capture.capture_times`): ``fit_motion`` then refits a fast box
    with them, as the labeller does.
    ``ValueError`` naming the operation when one is unknown or out of range; ``fit`` is not changed.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape != (len(fit.flow), 3):
        raise ValueError(f"points must be the fit's ({len(fit.flow)}, 3) source scan, got {pts.shape}")
    if not isinstance(ops, (list, tuple)) or not ops:
        raise ValueError("give at least one edit operation")
    boxes = fit.boxes.astype(np.float64).copy()
    box_T = fit.box_T.astype(np.float64).copy()
    kept = fit.kept.copy()
    prob = fit.motion_prob.astype(np.float64).copy()
    point_box = fit.point_box.copy()
    finite = np.isfinite(pts).all(axis=1)
    ground = fit.ground1 if fit.ground1 is not None else np.zeros(len(pts), bool)

    def move_rows(k: int) -> None:
        inside = points_in_boxes(pts, boxes[k:k + 1]) == 0
        point_box[inside & finite & ~ground & (point_box < 0)] = k
        kept[k] = True

    user_boxes = set(int(b) for b in fit.info.get("user_boxes", []))
    for op in ops:
        if not isinstance(op, dict) or op.get("op") not in EDIT_OPS:
            raise ValueError(f"unknown edit {op!r}; operations are {', '.join(EDIT_OPS)}")
        if op["op"] == "add_box":
            template = op.get("template")
            if template not in BOX_TEMPLATES:
                raise ValueError(f"edit {op!r}: template must be one of {', '.join(BOX_TEMPLATES)}")
            unknown = sorted(set(op) - {"op", "template", *_BOX_KEYS})
            if unknown:
                raise ValueError(f"edit {op!r}: unknown field {unknown[0]!r}")
            if "x" not in op or "y" not in op:
                raise ValueError(f"edit {op!r}: give the new box's x and y")
            size = [_size(op, key) if key in op else BOX_TEMPLATES[template][i]
                    for i, key in enumerate(("length", "width", "height"))]
            x, y = _number(op, "x"), _number(op, "y")
            z = _number(op, "z") if "z" in op else _ground_height(pts, ground, finite, x, y) + 0.5 * size[2]
            new = np.array([x, y, z, *size, _number(op, "yaw")])
            boxes = np.vstack([boxes, new[None]])
            box_T = np.concatenate([box_T, box_transforms(fit.ego_T, new[None], np.zeros((1, 3)))])
            prob = np.append(prob, 1.0)
            kept = np.append(kept, False)
            move_rows(len(boxes) - 1)
            user_boxes.add(len(boxes) - 1)
            continue
        k = _box(op, len(boxes))
        user_boxes.add(k)
        if op["op"] == "set_motion":
            motion = np.array([[_number(op, "dyaw"), _number(op, "dx"), _number(op, "dy")]])
            box_T[k] = box_transforms(fit.ego_T, boxes[k:k + 1], motion)[0]
            if not kept[k]:
                move_rows(k)
        elif op["op"] == "set_box":
            unknown = sorted(set(op) - {"op", "box", *_BOX_KEYS})
            if unknown:
                raise ValueError(f"edit {op!r}: unknown field {unknown[0]!r}")
            relative = box_motion(fit.ego_T, boxes[k], box_T[k])
            for i, key in enumerate(_BOX_KEYS):
                if key in op:
                    boxes[k, i] = _size(op, key) if key in ("length", "width", "height") else _number(op, key)
            box_T[k] = box_transforms(fit.ego_T, boxes[k:k + 1], relative[None])[0]
            if kept[k]:
                point_box[point_box == k] = -1
                move_rows(k)
        elif op["op"] == "set_dynamic":
            if not kept[k]:
                move_rows(k)
        elif op["op"] == "fit_motion":
            if target is None:
                raise ValueError(f"edit {op!r} needs the target scan")
            if not kept[k]:
                move_rows(k)
            box_T[k] = _fit_motion(fit, boxes, pts, point_box == k, k, box_T, target, capture)
        elif op["op"] == "refit_around":
            from .refit import refit_region

            if target is None:
                raise ValueError(f"edit {op!r} needs the target scan")
            radius = _number(op, "radius") if "radius" in op else REFIT_RADIUS
            r = refit_region(pts, ground, target, fit.ego_T, boxes, box_T, kept, prob, point_box,
                             centre=boxes[k, :3], radius=radius, held=set(user_boxes))
            boxes, box_T, kept, prob, point_box = r.boxes, r.box_T.copy(), r.kept.copy(), r.motion_prob.copy(), r.point_box.copy()
        else:  # set_static, delete
            point_box[point_box == k] = -1
            kept[k] = False
            if op["op"] == "delete":
                prob[k] = 0.0
    # Only the rows an edit touched get a new flow (those that changed box, or whose box's motion
    # changed); every other row keeps the fit's own.
    K0 = len(fit.boxes)
    moved_box = np.ones(len(boxes), bool)
    moved_box[:K0] = np.any(box_T[:K0] != fit.box_T, axis=(1, 2))
    touched = (point_box != fit.point_box) | ((point_box >= 0) & moved_box[np.maximum(point_box, 0)])
    flow = fit.flow.copy()
    if touched.any():
        flow[touched] = rigid_flow(pts, finite & touched, fit.ego_T, box_T, point_box)[touched]
    info = dict(fit.info, edits=list(fit.info.get("edits", [])) + [dict(op) for op in ops],
                user_boxes=sorted(user_boxes))
    K = len(boxes)
    return MotionFit(
        ego_T=fit.ego_T, boxes=boxes, box_T=box_T, motion_prob=prob, kept=kept,
        box_points=np.bincount(point_box[point_box >= 0], minlength=K)[:K].astype(np.int64),
        point_box=point_box, flow=flow, loss_history=fit.loss_history, timings=dict(fit.timings),
        config=fit.config, info=info, ground1=fit.ground1,
    )
