"""How well a motion fit explains the real second scan: the one label-quality definition.

For every finite, non-ground source row, warp it with the fit (``pc1 + fit.flow``, target frame)
and take ``d = min(nearest-neighbour distance to the real target scan, cap)`` with a KD-tree
(``cap`` = 1 m). Then

- ``quality`` = mean of ``d`` over those rows, metres, lower is better;
- ``outlier_share`` = fraction of those rows with ``d > outlier_m`` (0.3 m);
- the same two per box, on the rows the fit moves with that box (``fit.point_box == k``); NaN for
  boxes with no such rows.

The store, the CLI and the review queue all use :func:`label_quality`, so pairs are ranked for a
human look by the same numbers everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .labeller.fit import MotionFit

DEFAULT_CAP_M = 1.0
DEFAULT_OUTLIER_M = 0.3


@dataclass(frozen=True, eq=False)
class QualityReport:
    """Label quality of one fit against its real target scan (see the module docstring).

    quality: mean capped NN distance (m) over the scored rows, NaN when none are scored.
    outlier_share: fraction of scored rows farther than ``outlier_m``, NaN when none.
    n_points: number of scored rows (finite, non-ground source rows).
    box_quality / box_outlier_share: (K,) float64, the same per box on its scored rows (NaN = none).
    box_points: (K,) int64 scored rows per box.
    n_boxes: K; n_kept: boxes the fit keeps; cap_m / outlier_m: the two distances used.
    """

    quality: float
    outlier_share: float
    n_points: int
    box_quality: np.ndarray
    box_outlier_share: np.ndarray
    box_points: np.ndarray
    n_boxes: int
    n_kept: int
    cap_m: float
    outlier_m: float

    def to_dict(self) -> dict:
        """JSON-ready dict: floats and lists, NaN written as None."""

        def clean(x: float):
            return None if not math.isfinite(x) else float(x)

        return {
            "quality": clean(self.quality), "outlier_share": clean(self.outlier_share),
            "n_points": int(self.n_points),
            "box_quality": [clean(v) for v in self.box_quality.tolist()],
            "box_outlier_share": [clean(v) for v in self.box_outlier_share.tolist()],
            "box_points": [int(v) for v in self.box_points.tolist()],
            "n_boxes": int(self.n_boxes), "n_kept": int(self.n_kept),
            "cap_m": float(self.cap_m), "outlier_m": float(self.outlier_m),
        }


def _points(name: str, arr) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name} must be a float (N, 3) array, got {a.dtype} {a.shape}")
    return a


def target_distance(points: np.ndarray, target_points: np.ndarray, *, cap_m: float = DEFAULT_CAP_M,
                    workers: int = 1) -> np.ndarray:
    """``(P,)`` float64 each of ``points (P,3)`` (finite, the target's frame) nearest-neighbour
    distance to the finite rows of ``target_points (M,3)``, capped at ``cap_m`` (every point
    scores ``cap_m`` against a target with no finite row)."""
    from scipy.spatial import cKDTree

    tgt = np.asarray(target_points)
    tgt = tgt[np.isfinite(tgt).all(axis=1)].astype(np.float64)
    if len(tgt) == 0 or len(points) == 0:
        return np.full(len(points), float(cap_m))
    d, _ = cKDTree(tgt).query(np.asarray(points, dtype=np.float64), k=1, distance_upper_bound=cap_m, workers=workers)
    return np.minimum(d, cap_m)  # misses beyond the bound come back as inf


def label_quality(
    source_points: np.ndarray,
    fit: MotionFit,
    target_points: np.ndarray,
    *,
    ground: np.ndarray | None = None,
    cap_m: float = DEFAULT_CAP_M,
    outlier_m: float = DEFAULT_OUTLIER_M,
    workers: int = 1,
) -> QualityReport:
    """Score ``fit`` against the real target scan (module docstring).

    source_points: (N,3) float, every row of the source file, source frame (N = len(fit.flow)).
    target_points: (M,3) float, the real target scan, its own frame; non-finite rows are ignored
        (a target with no finite row scores every source row at ``cap_m``).
    ground: (N,) bool or None, source ground rows (excluded from every figure).
    cap_m: distances are clipped to this (m); outlier_m: a row farther than this is an outlier.
    workers: threads for the KD-tree query (-1 = all cores).
    """
    src = _points("source_points", source_points)
    tgt = _points("target_points", target_points)
    n = fit.flow.shape[0]
    if src.shape[0] != n:
        raise ValueError(f"source_points has {src.shape[0]} rows but the fit has {n}; they must be the same scan")
    if ground is not None:
        ground = np.asarray(ground)
        if ground.shape != (n,) or ground.dtype != np.bool_:
            raise ValueError(f"ground must be a ({n},) bool array, got {ground.dtype} {ground.shape}")
    if not (math.isfinite(cap_m) and cap_m > 0):
        raise ValueError(f"cap_m must be a positive distance, got {cap_m}")
    if not (math.isfinite(outlier_m) and 0 <= outlier_m):
        raise ValueError(f"outlier_m must be a non-negative distance, got {outlier_m}")

    warped = src.astype(np.float64) + fit.flow.astype(np.float64)
    scored = np.isfinite(warped).all(axis=1)
    if ground is not None:
        scored &= ~ground
    rows = np.flatnonzero(scored)
    d = target_distance(warped[rows], tgt, cap_m=cap_m, workers=workers)

    return _summarise(fit, rows, d, cap_m, outlier_m)


def _summarise(fit: MotionFit, rows: np.ndarray, d: np.ndarray, cap_m: float, outlier_m: float) -> QualityReport:
    """The report of the scored ``rows`` of ``fit`` at capped distances ``d`` (one per row)."""
    K = fit.boxes.shape[0]
    out = d > outlier_m
    pb = fit.point_box[rows]
    inbox = pb >= 0
    counts = np.bincount(pb[inbox], minlength=K)[:K].astype(np.int64)
    sums = np.bincount(pb[inbox], weights=d[inbox], minlength=K)[:K]
    outs = np.bincount(pb[inbox], weights=out[inbox].astype(np.float64), minlength=K)[:K]
    with np.errstate(invalid="ignore", divide="ignore"):
        box_quality = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        box_outliers = np.where(counts > 0, outs / np.maximum(counts, 1), np.nan)
    has = len(rows) > 0
    return QualityReport(
        quality=float(d.mean()) if has else float("nan"),
        outlier_share=float(out.mean()) if has else float("nan"),
        n_points=int(len(rows)), box_quality=box_quality, box_outlier_share=box_outliers,
        box_points=counts, n_boxes=int(K), n_kept=int(fit.kept.sum()), cap_m=float(cap_m),
        outlier_m=float(outlier_m),
    )


class QualityTracker:
    """:func:`label_quality` of one pair's fit while a reviewer edits it, at full resolution.

    The target's KD-tree is built once; :meth:`distances` queries again only the rows whose warped
    position moved since the last fit it saw (an edit moves one box's rows), so :meth:`report`
    after an edit costs a fraction of :func:`label_quality` and equals it.

    source_points: (N,3) float, every row of the source file, source frame. target_points: (M,3)
    float, the target scan, its frame. ground: (N,) bool or None, rows excluded from the report.
    """

    def __init__(self, source_points: np.ndarray, target_points: np.ndarray, *, ground: np.ndarray | None = None,
                 cap_m: float = DEFAULT_CAP_M, outlier_m: float = DEFAULT_OUTLIER_M) -> None:
        from scipy.spatial import cKDTree

        self._src = _points("source_points", source_points).astype(np.float64)
        tgt = _points("target_points", target_points)
        tgt = tgt[np.isfinite(tgt).all(axis=1)].astype(np.float64)
        self._tree = cKDTree(tgt) if len(tgt) else None
        n = len(self._src)
        if ground is not None and (np.shape(ground) != (n,) or np.asarray(ground).dtype != np.bool_):
            raise ValueError(f"ground must be a ({n},) bool array, got {np.asarray(ground).dtype} {np.shape(ground)}")
        self.ground = None if ground is None else np.asarray(ground)
        self.cap_m, self.outlier_m = float(cap_m), float(outlier_m)
        self._warped = np.full((n, 3), np.nan)
        self._d = np.full(n, np.nan)
        self.last_queried = 0
        """Rows queried by the latest :meth:`distances` call."""

    def distances(self, fit: MotionFit) -> np.ndarray:
        """``(N,)`` float64 capped nearest-target distance of every finite warped row of ``fit``
        (NaN where the row or its flow is not finite), as :func:`target_distance` gives them."""
        if fit.flow.shape != self._src.shape:
            raise ValueError(f"the fit has {len(fit.flow)} rows but the tracker's source has {len(self._src)}")
        warped = self._src + fit.flow.astype(np.float64)
        ok = np.isfinite(warped).all(axis=1)
        same = np.all(warped == self._warped, axis=1)
        todo = np.flatnonzero(ok & ~same)
        if len(todo):
            if self._tree is None:
                self._d[todo] = self.cap_m
            else:
                d, _ = self._tree.query(warped[todo], k=1, distance_upper_bound=self.cap_m)
                self._d[todo] = np.minimum(d, self.cap_m)
        self._d[~ok] = np.nan
        self._warped = warped
        self.last_queried = int(len(todo))
        return self._d.copy()

    def report(self, fit: MotionFit) -> QualityReport:
        """The :class:`QualityReport` of ``fit`` (what :func:`label_quality` returns)."""
        d_all = self.distances(fit)
        scored = np.isfinite(d_all)
        if self.ground is not None:
            scored &= ~self.ground
        rows = np.flatnonzero(scored)
        return _summarise(fit, rows, d_all[rows], self.cap_m, self.outlier_m)


def box_table(
    source_points: np.ndarray,
    fit: MotionFit,
    target_points: np.ndarray,
    *,
    ground: np.ndarray | None = None,
    gt_flow: np.ndarray | None = None,
    dt: float | None = None,
    report: QualityReport | None = None,
) -> list[dict]:
    """One JSON-ready row per kept box, the worst first: what a reviewer judges a fit's boxes by.

    source_points / target_points / ground: as :func:`label_quality` (``report``: its result,
    computed here when None). gt_flow: optional (N,3) ground-truth flow, which adds each box's EPE
    (mean end-point error over the rows it moves). dt: seconds between the scans, for speeds in
    m/s (None: no m/s). Keys: ``box`` (index into ``fit.boxes``), ``centre`` (3,) and ``size``
    (l, w, h) in m and ``yaw`` in rad (source frame), ``p_m``, ``speed_m_per_frame`` and
    ``speed_m_s`` (the box centre's x-y motion relative to the ego motion), ``yaw_rate_deg_per_frame``
    (its turn relative to the ego motion), ``n_points`` (rows it moves, scored rows only),
    ``quality`` and ``outlier_share`` (as the pair's, on its rows), ``epe``. Order: EPE when there is
    ground truth, else quality, highest first; boxes without a figure last.
    """
    from .labeller.flow import box_motion

    report = report or label_quality(source_points, fit, target_points, ground=ground)
    epe = None
    if gt_flow is not None:
        gt = _points("gt_flow", gt_flow)
        epe = np.linalg.norm(fit.flow.astype(np.float64) - gt.astype(np.float64), axis=1)
    rows = []
    for k in np.flatnonzero(fit.kept):
        box = fit.boxes[k].astype(np.float64)
        yaw, dx, dy = box_motion(fit.ego_T, box, fit.box_T[k])
        speed = float(np.hypot(dx, dy))
        mine = fit.point_box == k
        e = None
        if epe is not None:
            ok = mine & np.isfinite(epe)
            if ground is not None:
                ok &= ~np.asarray(ground)
            e = float(epe[ok].mean()) if ok.any() else None
        q, o = float(report.box_quality[k]), float(report.box_outlier_share[k])
        rows.append({
            "box": int(k), "centre": box[:3].tolist(), "size": box[3:6].tolist(), "yaw": float(box[6]),
            "p_m": float(fit.motion_prob[k]), "speed_m_per_frame": speed,
            "speed_m_s": None if not dt else speed / float(dt),
            "yaw_rate_deg_per_frame": float(np.degrees(yaw)),
            "n_points": int(report.box_points[k]),
            "quality": q if math.isfinite(q) else None, "outlier_share": o if math.isfinite(o) else None,
            "epe": e,
        })
    key = "epe" if gt_flow is not None else "quality"
    return sorted(rows, key=lambda r: (r[key] is None, -(r[key] or 0.0)))
