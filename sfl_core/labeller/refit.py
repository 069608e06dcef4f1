"""Re-run the labeller's movers pass in a region of a fit, the reviewer's boxes held: what the
edit ``refit_around`` does (:mod:`sfl_core.labeller.edit`).

Within ``radius`` (x-y, m) of a centre, the source rows that are finite, not ground and not moved
by a held box are searched again for movers by :func:`~sfl_core.labeller.movers.find_movers`
(candidates, screen, verification at full resolution), against the target rows around the region
that stand above the local ground. Held boxes are the reviewer's (every box an edit named) and
every kept box whose centre lies outside the region; the other kept boxes of the region are
released for the search, their motions given to it as hints. A released box that a found mover takes at least half the rows of is
replaced by it (it stays in the fit, static, motion probability 0); the others keep their motion
and whatever rows no new mover took. Each new mover is a kept box with the movers pass's motion
probability.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import apply_transform
from ..ops.knn import NNIndex
from ..preprocess.normals import estimate_normals
from .config import MoversConfig
from .flow import box_transforms

MAX_SAMPLE = 4000
"""Most region rows the candidate search samples (an even sample of them beyond that)."""


@dataclass(frozen=True)
class Refit:
    """The fit's per-box arrays and row assignment after a regional refit (new movers appended).

    boxes (K',7), box_T (K',4,4), kept (K',), motion_prob (K',), point_box (N,); found: the
    number of new movers; replaced: the released boxes a new mover replaced.
    """

    boxes: np.ndarray
    box_T: np.ndarray
    kept: np.ndarray
    motion_prob: np.ndarray
    point_box: np.ndarray
    found: int
    replaced: tuple[int, ...]


def refit_region(points1: np.ndarray, ground1: np.ndarray, points2: np.ndarray, ego_T: np.ndarray,
                 boxes: np.ndarray, box_T: np.ndarray, kept: np.ndarray, motion_prob: np.ndarray,
                 point_box: np.ndarray, *, centre: np.ndarray, radius: float, held: set[int],
                 config: MoversConfig | None = None) -> Refit:
    """Search the region of ``radius`` m around ``centre`` (x-y, source frame) for movers again
    (module docstring).

    points1: (N,3) every source row, sensor frame 1, z up; ground1: (N,) bool its ground rows;
    points2: (M,3) the target scan, frame 2; ego_T: (4,4) source -> target. boxes / box_T /
    kept / motion_prob / point_box: the fit's, not changed. held: box indices the search must
    leave as they are. ``ValueError`` for a radius outside 1-30 m.
    """
    from .movers import find_movers

    if not 1.0 <= float(radius) <= 30.0:
        raise ValueError(f"the refit radius must be 1 to 30 m, got {radius:g}")
    config = config or MoversConfig()
    pts = np.asarray(points1)
    finite = np.isfinite(pts).all(axis=1)
    c = np.asarray(centre, dtype=np.float64)[:2]
    near = finite & (np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]) < radius)
    K = len(boxes)
    inside = np.hypot(boxes[:, 0] - c[0], boxes[:, 1] - c[1]) < radius
    released = np.flatnonzero(kept & inside & ~np.isin(np.arange(K), sorted(held)))
    free = near & ~ground1 & ((point_box < 0) | np.isin(point_box, released))

    # The target around the region, above the local ground (the source's ground rows there, moved
    # into the target frame, give its height).
    tgt = np.asarray(points2, dtype=np.float64)
    tgt = tgt[np.isfinite(tgt).all(axis=1)]
    c2 = apply_transform(ego_T, np.array([[c[0], c[1], 0.0]]), dtype=np.float64)[0]
    reach = radius + config.search + 3.0
    tgt = tgt[np.hypot(tgt[:, 0] - c2[0], tgt[:, 1] - c2[1]) < reach]
    g = apply_transform(ego_T, pts[near & ground1].astype(np.float64), dtype=np.float64)
    if len(g) >= 3:
        A = np.column_stack([g[:, 0], g[:, 1], np.ones(len(g))])
        plane = np.linalg.lstsq(A, g[:, 2], rcond=None)[0]
        tgt = tgt[tgt[:, 2] - (tgt[:, :2] @ plane[:2] + plane[2]) > 0.2]
    unchanged = Refit(boxes, box_T, kept, motion_prob, point_box, 0, ())
    if np.count_nonzero(free) < config.min_residual_rows or len(tgt) < 10:
        return unchanged
    rows = np.flatnonzero(free)
    sample = rows if len(rows) <= MAX_SAMPLE else rows[np.linspace(0, len(rows) - 1, MAX_SAMPLE).astype(np.int64)]
    index = NNIndex(tgt)
    normals = estimate_normals(tgt.astype(np.float32), knn=12).astype(np.float64)
    from .flow import box_motion

    motions = np.array([box_motion(ego_T, boxes[k], box_T[k]) for k in released]).reshape(-1, 3)
    found = find_movers(pts, free, ground1, tgt, ego_T, config, sample_rows=sample, index=index,
                        tgt_normals=normals, hints=(boxes[released], motions))
    if found.n == 0:
        return unchanged

    pb = point_box.copy()
    new_boxes = np.concatenate([boxes, found.boxes])
    new_T = np.concatenate([box_T, box_transforms(ego_T, found.boxes, found.motion)])
    new_kept = np.concatenate([kept, np.ones(found.n, bool)])
    new_prob = np.concatenate([motion_prob, np.full(found.n, config.motion_prob)])
    taken = np.zeros(len(pts), bool)
    for j, r in enumerate(found.rows):
        r = r[free[r]]
        pb[r] = K + j
        taken[r] = True
    replaced = []
    for k in released:
        mine = point_box == k
        if mine.any() and np.count_nonzero(mine & taken) >= 0.5 * np.count_nonzero(mine):
            pb[mine & ~taken] = -1
            new_kept[k] = False
            new_prob[k] = 0.0
            replaced.append(int(k))
    return Refit(new_boxes, new_T, new_kept, new_prob, pb, found.n, tuple(replaced))
