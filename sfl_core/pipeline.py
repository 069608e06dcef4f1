"""The one place that knows the order of the labelling steps.

    pair -> preprocess                          sfl_core.preprocess
         -> initial ego (or the poses')         labeller.ego.estimate_ego
         -> anchors (+ residual seeds)          labeller.anchors
         -> optimise                            labeller.optimize.optimize_motion
         -> keep boxes, assign every row        labeller.keep.keep_boxes
         -> movers the boxes missed             labeller.movers.find_movers
         -> slow movers, with the next scan     labeller.next_scan.next_scan_movers (when given one)
         -> moving boxes by capture time        labeller.capture.refit_with_capture_time
         -> polish ego on static rows           labeller.ego.polish_ego
         -> boxes' vertical rise, rigid flow    labeller.flow
         -> MotionFit

``estimate(pair, config)`` runs them for one pair and returns a :class:`MotionFit` whose flow is
defined for every row of the source file. With ``pose_ego`` (the ego motion the scans' poses
give), ``config.ego_mode`` says what the pose is worth: ignored (``estimate``), held
(``poses``: no initial search, the optimiser moves only the boxes, no polish) or the start of
the estimate (``poses-init``); the fit's ``info["ego"]`` records the mode used and how far the
final ego motion is from the pose. With ``next_scan`` (the scan after the pair's target) the movers
too slow for one interval to show are looked for over two; ``info["next_scan"]`` says what was
found, kept, and contradicted by the pair.
"""

from __future__ import annotations

import importlib
import json
import time
from dataclasses import replace
from functools import partial
from typing import Any, Callable

import numpy as np

from .frames import apply_transform
from .labeller.anchors import grid_anchors, residual_seeds, segments
from .labeller.capture import capture_times, refit_with_capture_time
from .labeller.config import LabellerConfig, resolve_labeller_config
from .labeller.distance import hidden_from_sensor, plane_residual, vertical_fov
from .labeller.ego import ego_disagreement, estimate_ego, off_plane_part, polish_ego
from .labeller.fit import MotionFit
from .labeller.flow import box_motion, box_transforms, ground_rises, rigid_flow, vertical_offsets
from .labeller.keep import keep_boxes, lowest_rows
from .labeller.movers import find_movers
from .labeller.next_scan import next_scan_movers
from .labeller.optimize import optimize_motion
from .ops.boxes import bev_iou, grown_box
from .ops.knn import NNIndex
from .ops.so3 import is_rigid
from .preprocess.pipeline import PreparedPair, preprocess
from .types import Scan, ScanPair

# The steps import Open3D (normals, pieces) and scipy's trees and graphs lazily, so that reading
# files or scoring stays light. A fit needs them all: importing them with this module (about
# 1.8 s) keeps the first fit of a process as fast as the next ones, and a server or a batch that
# imports the pipeline before its first pair pays them before any pair is waiting.
for _module in ("open3d", "scipy.spatial", "scipy.sparse.csgraph"):
    importlib.import_module(_module)

FIT_SOFTWARE = "sfl"


def overlap_share(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bird's-eye-view intersection of boxes ``a (K,7)`` and ``b (S,7)`` as a share of the
    smaller footprint of each pair, ``(K,S)`` in [0, 1]."""
    iou = bev_iou(a, b)
    area_a = (a[:, 3] * a[:, 4])[:, None]
    area_b = (b[:, 3] * b[:, 4])[None, :]
    inter = iou * (area_a + area_b) / (1.0 + iou)
    return inter / np.minimum(area_a, area_b)


def _ground_height(pair: ScanPair, prepared: PreparedPair) -> float:
    """Height of the ground under the sensor (m), from the fitted ground rows near the origin."""
    g = pair.pc1[prepared.ground1]
    near = g[np.hypot(g[:, 0], g[:, 1]) < 15.0] if len(g) else g
    if len(near) >= 20:
        return float(np.median(near[:, 2]))
    if len(prepared.pc1):
        return float(np.percentile(prepared.pc1[:, 2], 2))
    return 0.0


def estimate(
    pair: ScanPair,
    config: LabellerConfig | str = "argoverse2",
    *,
    on_step: Callable[[dict[str, Any]], None] | None = None,
    step_every: int = 10,
    prepared: PreparedPair | None = None,
    pose_ego: np.ndarray | None = None,
    next_scan: Scan | None = None,
    next_pose_ego: np.ndarray | None = None,
) -> MotionFit:
    """Fit boxes and motions to ``pair`` and return the flow of every row of ``pair.pc1``.

    pair: the two scans, lidar frame (z up), every row of their files.
    config: a :class:`LabellerConfig` or a preset name (``kitti``, ``argoverse2``, ``nuscenes``, ``fast``).
    on_step: optional observer, called every ``step_every`` optimiser iterations with the current
    boxes, motion probabilities, ego transform and ego-warped sample (see ``optimize_motion``).
    prepared: reuse an existing preprocessing of this pair (skips that step).
    pose_ego: (4,4) the ego motion the pair's poses give (source -> target, ``inv(pose2) @
    pose1``), or None; used as ``config.ego_mode`` says (module docstring). Without it every mode
    estimates, and ``info["ego"]["note"]`` says so.
    next_scan: optional, the scan one interval after ``pair.pc2`` (its own sensor frame): movers
    too slow for one interval to show are looked for against it (:mod:`sfl_core.labeller.next_scan`,
    ``info["next_scan"]`` says what it found). next_pose_ego: (4,4) source -> next scan from the
    poses (``inv(pose3) @ pose1``), used as ``pose_ego`` is.
    The fit's ``ground1`` is the preprocessing's ground mask of the source, (N,) bool over every
    row of ``pair.pc1``, so callers need not preprocess the pair again to read it.
    """
    cfg = resolve_labeller_config(config)
    mode, pose_ego, ego_note = _ego_mode(cfg.ego_mode, pose_ego)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    t = time.perf_counter()
    prep = prepared if prepared is not None else preprocess(pair, cfg.preprocess)
    index = NNIndex(prep.pc2.astype(np.float64))
    timings["preprocess"] = time.perf_counter() - t

    t = time.perf_counter()
    if mode == "poses":
        ego0, ego_report = pose_ego, {"chosen": "poses"}
    else:
        ego0, ego_report = estimate_ego(prep.pc1, prep.pc2, config=cfg.ego, tgt_normals=prep.normals2, index=index,
                                        prior=pose_ego if mode == "poses-init" else None)
    timings["ego_init"] = time.perf_counter() - t

    t = time.perf_counter()
    ground_z = _ground_height(pair, prep)
    anchors = grid_anchors(prep.pc1, cfg.anchors, ground_z=ground_z) if cfg.anchors.layout == "grid" else np.zeros((0, 7))
    n_grid = len(anchors)
    motion0 = np.zeros((n_grid, 3))
    logits = np.full(n_grid, cfg.optimize.initial_logit)
    n_seeds = 0
    seg = segments(prep.pc1, eps=cfg.anchors.segment_eps)
    if cfg.seeds:
        warped = apply_transform(ego0, prep.pc1, dtype=np.float64)
        sb, sm, _ = residual_seeds(prep.pc1, warped, index, cfg.anchors, tgt_normals=prep.normals2,
                                   tau=cfg.optimize.truncation, mix=cfg.optimize.point_to_point,
                                   slack=cfg.optimize.tangential_slack, ego_T=ego0,
                                   segment_labels=seg)
        n_seeds = len(sb)
        if n_seeds and n_grid:
            # A seed knows where an object is and how it moved; grid anchors over the same
            # object would only compete with it for its points.
            keep = ~(overlap_share(anchors, sb) > cfg.anchors.seed_overlap).any(axis=1)
            anchors, motion0, logits = anchors[keep], motion0[keep], logits[keep]
            n_grid = len(anchors)
        if n_seeds:
            anchors = np.concatenate([anchors, sb])
            motion0 = np.concatenate([motion0, sm])
            logits = np.concatenate([logits, np.full(n_seeds, cfg.optimize.seed_logit)])
    timings["anchors"] = time.perf_counter() - t

    t = time.perf_counter()
    fov = vertical_fov(pair.pc2[pair.valid2], cfg.preprocess.sensor_origin)
    res = optimize_motion(
        prep.pc1, prep.normals1, prep.pc2, prep.normals2, ego_T0=ego0, anchors=anchors,
        init_motion=motion0, init_logit=logits, config=cfg.optimize, index=index,
        on_step=on_step, step_every=step_every, sensor=tuple(cfg.preprocess.sensor_origin),
        fov=fov, fix_ego=mode == "poses",
    )
    if mode == "poses":
        res = replace(res, ego_T=pose_ego.copy())  # exactly the pose, not its float32 round trip
    timings["optimize"] = time.perf_counter() - t

    t = time.perf_counter()
    ground1 = prep.ground1
    lim = cfg.polish.crop_limit
    finite = pair.valid1 & np.isfinite(pair.pc1).all(axis=1)
    inside = finite & (np.abs(pair.pc1[:, 0]) < lim) & (np.abs(pair.pc1[:, 1]) < lim)
    cost = partial(plane_residual, index=index, tgt_normals=prep.normals2, mix=cfg.optimize.point_to_point,
                   tau=cfg.optimize.truncation, slack=cfg.optimize.tangential_slack)
    hidden = None if cfg.optimize.hidden_cost is None else partial(
        hidden_from_sensor, sensor=cfg.preprocess.sensor_origin, fov=fov,
        min_cos=cfg.optimize.hidden_cos, drop=cfg.optimize.hidden_drop)
    chosen = keep_boxes(res, cfg.keep, points=pair.pc1, finite=finite, ground=ground1, crop=inside,
                        sample=prep.pc1, sample_normals=prep.normals1, segments=seg, cost=cost, hidden=hidden,
                        hidden_cost=cfg.optimize.hidden_cost or 0.0, sensor=cfg.preprocess.sensor_origin)
    kept, tight, counts, point_box = chosen.kept, chosen.boxes, chosen.counts, chosen.point_box.copy()
    box_T, motion_prob = chosen.box_T, res.motion_prob
    timings["boxes_to_flow"] = time.perf_counter() - t

    t = time.perf_counter()
    n_movers = 0
    if cfg.movers.enabled:
        valid2 = pair.valid2 & np.isfinite(pair.pc2).all(axis=1)
        hinted = ~kept & (res.motion_prob >= cfg.movers.hint_probability)
        small = np.flatnonzero(kept & (tight[:, 3] < cfg.movers.refit_length))
        long_ = np.flatnonzero(kept & (tight[:, 3] > cfg.movers.max_face_length))
        big = np.flatnonzero(kept & (tight[:, 3] >= cfg.movers.refit_length)
                             & (np.hypot(chosen.motion[:, 1], chosen.motion[:, 2]) >= cfg.movers.min_motion))
        found = find_movers(
            pair.pc1, prep.crop1 & ~ground1 & finite & (point_box < 0), ground1,
            pair.pc2[prep.crop2 & ~prep.ground2 & valid2], res.ego_T, cfg.movers,
            sample_rows=prep.idx1, index=index, tgt_normals=prep.normals2,
            hints=(res.boxes[hinted], res.motion[hinted]),
            refits=(tuple(np.flatnonzero(point_box == k) for k in small), tight[small], chosen.motion[small]),
            moving=(tight[big], chosen.motion[big]),
            faces=(tuple(np.flatnonzero(point_box == k) for k in long_), tight[long_], chosen.motion[long_]),
            sensor=tuple(cfg.preprocess.sensor_origin),
        )
        n_movers = found.n
        box_T = box_T.copy()
        for k, action, m in zip(small, found.refits, found.refit_motion):
            if action == "move":
                box_T[k] = box_transforms(res.ego_T, tight[k:k + 1], m[None])[0]
            elif action == "drop":
                kept[k] = False
                point_box[point_box == k] = -1
        for k, ok in zip(long_, found.faces):
            if not ok:  # a wall or fence slid along itself
                kept[k] = False
                point_box[point_box == k] = -1
        if found.joins:
            counts, tight = counts.copy(), tight.copy()
        for j, rows in found.joins:
            # The part of a moving object its box left out moves with it; the box grows to hold it.
            k = big[j]
            if not kept[k]:
                continue  # dropped above: a face slid along itself
            point_box[rows] = k
            counts[k] += len(rows)
            tight[k] = grown_box(tight[k], pair.pc1[rows])
        if found.n:
            tight, kept, counts, box_T, motion_prob = _add_movers(
                pair, cfg, res.ego_T, found, finite, ground1, point_box, tight, kept, counts, box_T, motion_prob)
    timings["movers"] = time.perf_counter() - t

    t = time.perf_counter()
    next_report: dict[str, Any] = {"skipped": "no next scan given"}
    if next_scan is not None and cfg.movers.enabled:
        valid2 = pair.valid2 & np.isfinite(pair.pc2).all(axis=1)
        static = inside & (point_box < 0)
        if not cfg.polish.with_ground:
            static &= ~ground1
        later = next_scan_movers(
            pair, next_scan, cfg, ego_T=res.ego_T, free=prep.crop1 & ~ground1 & finite & (point_box < 0),
            static=static, ground1=ground1, points2=pair.pc2[prep.crop2 & ~prep.ground2 & valid2],
            mode=mode, pose_ego=next_pose_ego)
        next_report = later.report
        n_movers += later.n
        if later.n:
            tight, kept, counts, box_T, motion_prob = _add_movers(
                pair, cfg, res.ego_T, later, finite, ground1, point_box, tight, kept, counts, box_T, motion_prob)
    timings["next_scan"] = time.perf_counter() - t

    t = time.perf_counter()
    box_T, capture_report = _capture_step(pair, prep, cfg, res.ego_T, tight, box_T, kept, point_box)
    timings["capture"] = time.perf_counter() - t

    t = time.perf_counter()
    ego_T = res.ego_T
    box_T = box_T.copy()  # the rises below are added in place
    polish_report: dict = {}
    if mode == "poses":
        polish_report = {"skipped": "the ego motion is held at the poses'"}
    elif cfg.polish.enabled:
        static = inside & (point_box < 0)
        if not cfg.polish.with_ground:
            static &= ~ground1
        ego_T, polish_report = polish_ego(res.ego_T, pair, static, cfg.polish, ground2=prep.ground2)
        # The polish (ground included) fixes height, roll and pitch far better than the
        # optimiser's non-ground points do; boxes ride on the same ground, so they take that part
        # of the correction. Their planar motion (yaw, x, y) was fitted to their own points and
        # stays as it is.
        box_T = off_plane_part(ego_T @ np.linalg.inv(res.ego_T)) @ box_T
    if cfg.keep.vertical == "surfaces":
        box_T[:, 2, 3] += vertical_offsets(prep.pc1, tight, box_T, kept, index, prep.normals2)
    elif cfg.keep.vertical == "ground":
        box_T[:, 2, 3] += ground_rises(tight, box_T, ego_T, kept, pair.pc2[prep.ground2])
    flow = rigid_flow(pair.pc1, finite, ego_T, box_T, point_box)
    timings["polish_and_flow"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_all

    # The fit keeps every non-empty optimised box (kept or not: the threshold J of the
    # augmentation and the review sliders re-decide from P_M); empty ones are dropped.
    keep = (counts > 0) | kept
    remap = np.full(len(keep) + 1, -1, dtype=np.int64)
    remap[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
    point_box = remap[point_box]  # -1 maps to the last slot, which stays -1

    ego_info: dict[str, Any] = {"mode": mode, "requested": cfg.ego_mode, "note": ego_note, "dt_m": None,
                                "drot_deg": None, "pose_T": None if pose_ego is None else pose_ego.tolist()}
    if pose_ego is not None:
        ego_info["dt_m"], ego_info["drot_deg"] = ego_disagreement(pose_ego, ego_T)

    return MotionFit(
        ego_T=ego_T, boxes=tight[keep], box_T=box_T[keep], motion_prob=motion_prob[keep], kept=kept[keep],
        box_points=counts[keep].astype(np.int64), point_box=point_box, flow=flow, ground1=ground1,
        loss_history=res.loss_history, timings=timings, config=json.loads(json.dumps(cfg.to_dict())),
        info={
            "pair": pair.name, "n_grid_anchors": n_grid, "n_seeds": n_seeds, "n_movers": n_movers,
            "n_empty_dropped": int((~keep).sum()),
            "n_fit_points": [int(len(prep.pc1)), int(len(prep.pc2))],
            "iterations": res.iterations,
            "alpha": res.alpha, "terms": res.terms, "ego_init": ego_report, "polish": polish_report,
            "ground_z": ground_z, "preprocess_timings": dict(prep.timings), "software": FIT_SOFTWARE,
            "ego": ego_info, "capture": capture_report, "next_scan": next_report,
        },
    )


def _add_movers(pair: ScanPair, cfg: LabellerConfig, ego_T: np.ndarray, found, finite: np.ndarray, ground1: np.ndarray,
                point_box: np.ndarray, tight: np.ndarray, kept: np.ndarray, counts: np.ndarray, box_T: np.ndarray,
                motion_prob: np.ndarray) -> tuple[np.ndarray, ...]:
    """The fit's boxes with ``found``'s movers (``boxes``, ``motion``, ``rows``) appended:
    ``(tight, kept, counts, box_T, motion_prob)``; ``point_box`` gives their rows (in place),
    and a mover's lowest rows (bumpers, tyres, feet) move with it, as a kept box's do."""
    for j, rows in enumerate(found.rows):
        point_box[rows] = len(tight) + j
    low = lowest_rows(pair.pc1, finite & (point_box < 0), ground1, found.boxes,
                      margin=cfg.keep.assign_margin, reach=cfg.keep.ground_reach)
    point_box[low >= 0] = len(tight) + low[low >= 0]
    counts = np.concatenate([counts, np.bincount(low[low >= 0], minlength=found.n)
                             + [len(r) for r in found.rows]]).astype(np.int64)
    return (np.concatenate([tight, found.boxes]), np.concatenate([kept, np.ones(found.n, bool)]), counts,
            np.concatenate([box_T, box_transforms(ego_T, found.boxes, found.motion)]),
            np.concatenate([motion_prob, np.full(found.n, cfg.movers.motion_prob)]))


def _capture_step(pair: ScanPair, prep: PreparedPair, cfg: LabellerConfig, ego_T: np.ndarray, boxes: np.ndarray,
                  box_T: np.ndarray, kept: np.ndarray, point_box: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """``(box_T (K,4,4), report)``: the kept moving boxes refitted with the rows' capture times
    when both scans record them (a new array where a box changed), and what was done, or why
    not, for ``info["capture"]``."""
    if not cfg.capture.enabled:
        return box_T, {"skipped": "disabled"}
    times = capture_times(pair)
    if times is None:
        return box_T, {"skipped": "the scans record no per-point capture time" if pair.time1 is None or pair.time2 is None
                       else "the pair has no increasing sweep timestamps"}
    time1, time2, dt = times
    # Each kept box's planar motion relative to the ego motion, about its own (grown) box's
    # ego-moved centre: exact for the planar transforms the keep and movers steps build.
    on = np.flatnonzero(kept)
    motion = np.array([box_motion(ego_T, boxes[k], box_T[k]) for k in on]).reshape(-1, 3)
    fast = np.hypot(motion[:, 1], motion[:, 2]) >= cfg.capture.min_motion
    cand, motion = on[fast], motion[fast]
    if not len(cand):
        return box_T, {"boxes": 0, "refitted": 0, "dt_s": dt}
    order = np.argsort(point_box, kind="stable")
    bounds = np.searchsorted(point_box[order], np.stack([cand, cand + 1]))
    rows = tuple(order[a:b] for a, b in bounds.T)
    valid2 = pair.valid2 & np.isfinite(pair.pc2).all(axis=1)
    on2 = prep.crop2 & ~prep.ground2 & valid2
    new, done = refit_with_capture_time(
        pair.pc1, time1, pair.pc2[on2], time2[on2], ego_T, dt, boxes[cand], rows, motion,
        cfg.capture, sensor=tuple(cfg.preprocess.sensor_origin))
    if done.any():
        box_T = box_T.copy()
        box_T[cand[done]] = box_transforms(ego_T, boxes[cand[done]], new[done])
    return box_T, {"boxes": int(len(cand)), "refitted": int(done.sum()), "dt_s": dt}


def _ego_mode(requested: str, pose_ego) -> tuple[str, np.ndarray | None, str | None]:
    """``(mode used, pose ego motion as (4,4) float64 or None, note)`` for ``requested`` mode and
    the pair's ``pose_ego``: a mode that needs a pose falls back to ``estimate`` without one.
    ``ValueError`` when ``pose_ego`` is not a rigid (4,4) transform."""
    if pose_ego is not None:
        T = np.asarray(pose_ego, dtype=np.float64)
        if T.shape != (4, 4) or not is_rigid(T, atol=1e-4):
            raise ValueError(f"pose_ego must be a rigid (4, 4) transform (source -> target), got shape {T.shape}"
                             + ("" if T.shape != (4, 4) else " with a part that is not a rotation and translation"))
        pose_ego = T
    if requested == "estimate" or pose_ego is not None:
        return requested, pose_ego, None
    return "estimate", None, (f"ego mode {requested!r} needs a pose ego motion and none was given; "
                              "estimated from the scans")
