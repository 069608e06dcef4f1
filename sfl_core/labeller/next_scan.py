"""Movers found against the scan after the pair: objects too slow for one scan interval to show.

A car creeping at 1 m/s moves 0.1 m between two scans 0.1 s apart. Seen side-on, only its ends
show that, and from two scans they barely do: the scans sample its faces at other azimuths, and
the step is about what the sampling hides. Over two intervals it moves 0.2 m, twice as far for
the same sampling. Given the sequence's next scan (scan 3, one interval after the pair's target),
this step:

1. **Ego motion to scan 3**: the pair's ego motion applied twice (the same ego speed), robust ICP
   from it on the preprocessed scans (or the poses' transform, as the pair's ego mode says), then
   the same polish on the rows nothing moves;
2. **Movers to scan 3**: the movers pass (:func:`~sfl_core.labeller.movers.find_movers`) from the
   source onto scan 3 over the rows nothing has moved yet (no kept box, no mover of the pair):
   every rule it applies to the pair, at twice the displacement;
3. **Small objects only** (``max_length``): along a longer face the rows' pattern moves with the
   sensor by the same step every interval, so the next scan would repeat the pair's artefact;
4. **The pair must agree**: each object found there moves over one interval by half its motion
   (constant speed and yaw rate), and that half motion must fit its rows to the pair's target at
   least as well as standing does (``max_misfit``). An object that only seems to move against
   scan 3 (a new view of it, a part hidden in one scan) is not taken on that evidence alone.

The objects kept join the fit as the movers pass's do, with that half motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..frames import apply_transform
from ..ops.knn import NNIndex
from ..ops.planar_icp import apply_planar_motion
from ..preprocess.pipeline import preprocess
from ..types import Scan, ScanPair
from .config import LabellerConfig
from .ego import estimate_ego, polish_ego
from .movers import _distance, _local_target, find_movers

__all__ = ["NextScanMovers", "next_scan_movers"]


@dataclass(frozen=True, eq=False)
class NextScanMovers:
    """What :func:`next_scan_movers` found: J objects.

    boxes: (J,7) source frame; motion: (J,3) ``[yaw, tx, ty]`` over one interval, relative to the
    pair's ego motion about the box's ego-moved centre (the movers pass's convention); rows: J
    arrays of the source file's rows each object moves. ego_T: (4,4) source -> scan 3.
    report: what the step did, for the fit's info (JSON-ready).
    """

    boxes: np.ndarray
    motion: np.ndarray
    rows: tuple[np.ndarray, ...]
    ego_T: np.ndarray | None = None
    report: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of movers kept."""
        return len(self.boxes)


def next_scan_movers(
    pair: ScanPair,
    next_scan: Scan,
    config: LabellerConfig,
    *,
    ego_T: np.ndarray,
    free: np.ndarray,
    static: np.ndarray,
    ground1: np.ndarray,
    points2: np.ndarray,
    mode: str = "estimate",
    pose_ego: np.ndarray | None = None,
) -> NextScanMovers:
    """Movers of ``pair``'s source found against ``next_scan`` (module docstring).

    pair: the pair being labelled, every row of its files, sensor frames, z up. next_scan: the
    scan one interval after ``pair.pc2``, its own sensor frame. ego_T: (4,4) the pair's ego
    motion (source -> target). free: (N,) bool the source rows nothing moves yet (finite,
    non-ground, inside the crop); static: (N,) bool the rows the ego polish may use (as the
    pair's polish does: nothing moves them, ground as ``config.polish`` says); ground1: (N,) bool the source's ground rows. points2: (M,3) the
    pair's target rows the movers pass registers onto (finite, non-ground, inside the crop).
    mode: the pair's ego mode (``"estimate"``, ``"poses-init"`` or ``"poses"``); pose_ego: (4,4)
    source -> scan 3 from the poses, used as ``mode`` says.
    """
    if next_scan.frame != "lidar" or next_scan.points.shape[1] != 3:
        raise ValueError(f"the next scan must be a lidar-frame (N,3) scan, got frame {next_scan.frame!r}")
    empty = NextScanMovers(np.zeros((0, 7)), np.zeros((0, 3)), ())
    if not config.next_scan.enabled:
        return NextScanMovers(empty.boxes, empty.motion, (), report={"skipped": "disabled in the settings"})
    triple = ScanPair(pc1=pair.pc1, pc2=next_scan.points, valid1=pair.valid1, valid2=next_scan.valid,
                      intensity1=pair.intensity1, intensity2=next_scan.intensity, name=f"{pair.name} -> next")
    prep = preprocess(triple, config.preprocess)
    if len(prep.pc2) < 10:
        return NextScanMovers(empty.boxes, empty.motion, (), report={"skipped": "the next scan has too few rows"})
    index = NNIndex(prep.pc2.astype(np.float64))
    if mode == "poses" and pose_ego is not None:
        ego13, how = np.asarray(pose_ego, dtype=np.float64), "poses"
    else:
        prior = pose_ego if mode == "poses-init" and pose_ego is not None else ego_T @ ego_T
        ego13, _ = estimate_ego(prep.pc1, prep.pc2, config=config.ego, tgt_normals=prep.normals2, index=index,
                                prior=prior)
        how = "estimated from the pair's ego motion twice"
        if config.polish.enabled:
            ego13, _ = polish_ego(ego13, triple, static, config.polish, ground2=prep.ground2)
    valid3 = next_scan.valid & np.isfinite(next_scan.points).all(axis=1)
    sensor = tuple(config.preprocess.sensor_origin)
    found = find_movers(pair.pc1, free & prep.crop1, ground1, next_scan.points[prep.crop2 & ~prep.ground2 & valid3],
                        ego13, config.movers, sample_rows=prep.idx1, index=index, tgt_normals=prep.normals2,
                        sensor=sensor, max_length=config.next_scan.max_length)
    small = np.max(found.boxes[:, 3:5], axis=1) < config.next_scan.max_length if found.n else np.zeros(0, bool)
    report = {"ego": how, "found": int(found.n), "kept": 0, "contradicted": 0, "too_long": int((~small).sum())}
    if not small.any():
        return NextScanMovers(empty.boxes, empty.motion, (), ego13, report)
    half = found.motion / 2.0
    target, normals = _local_target(points2, pair.pc1, ego_T, list(found.boxes), config.movers, sensor)
    if target is None:
        report.update(contradicted=int(small.sum()))
        return NextScanMovers(empty.boxes, empty.motion, (), ego13, report)
    keep = np.zeros(found.n, bool)
    for j in np.flatnonzero(small):
        rows = found.rows[j]
        warped = apply_transform(ego_T, pair.pc1[rows], dtype=np.float64)
        centre = apply_transform(ego_T, found.boxes[j, None, :3], dtype=np.float64)[0]
        still = float(_distance(warped, target, normals, config.movers).mean())
        moved = float(_distance(apply_planar_motion(warped, centre, half[j]), target, normals, config.movers).mean())
        keep[j] = moved <= still + config.next_scan.max_misfit
    report.update(kept=int(keep.sum()), contradicted=int((small & ~keep).sum()))
    on = np.flatnonzero(keep)
    return NextScanMovers(found.boxes[on], half[on], tuple(found.rows[j] for j in on), ego13, report)
