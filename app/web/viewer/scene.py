"""What the 3D view draws, as arrays: colour scales, box wireframes, flow vectors, the legend, and
:class:`PairScene` (one pair with its current fit, read from the store by :func:`load_pair_scene`).

Pure numpy; nothing here talks to viser (see :mod:`app.web.viewer.tab`).
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

LAYER_COLOURS: dict[str, tuple[int, int, int]] = {
    "source": (31, 119, 180),
    "target": (255, 127, 14),
    "warped": (44, 160, 44),
    "flow": (140, 86, 75),
    "flow_moving": (214, 39, 40),
    "preview": (148, 103, 189),
    "preview_dynamic": (214, 39, 40),
    "moving": (214, 39, 40),
    "unscored": (160, 160, 160),
    "network": (227, 119, 194),
}
"""RGB of each layer (and of moving rows in the source's "dynamic" colouring)."""

PM_STOPS = np.array([
    [0.00, 68, 1, 84], [0.25, 59, 82, 139], [0.50, 33, 145, 140], [0.75, 94, 201, 98], [1.00, 253, 231, 37],
])
"""Colour scale of the motion probability P_M in [0, 1] (value, R, G, B): purple (static) to yellow (moving)."""
EPE_STOPS = np.array([
    [0.00, 26, 152, 80], [0.05, 166, 217, 106], [0.10, 254, 224, 139], [0.30, 244, 109, 67], [0.50, 165, 0, 38],
])
"""Colour scale of the per-point end-point error, metres: green under 5 cm to dark red at 0.5 m and above
(also of the per-point residual to the target, the same distances without ground truth)."""
MOTION_STOPS = np.array([
    [0.05, 69, 117, 180], [0.20, 116, 173, 209], [0.50, 254, 224, 144], [1.00, 244, 109, 67], [2.00, 165, 0, 38],
])
"""Colour scale of a row's motion beyond the ego motion, metres per frame: blue at 5 cm (the
Argoverse 2 threshold of dynamic) to dark red at 2 m and above; slower rows are grey."""
STATIC_SPEED = 0.05
"""Rows moving less than this (m per frame, beyond the ego motion) are static in the motion colours."""
RESIDUAL_CAP = 1.0
"""The per-point residual is the nearest-neighbour distance (m) of the warped row to the target, capped here."""

_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])
_BRACKET = 0.25


def colour_scale(values: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """``values (N,)`` float -> ``(N,3) uint8`` by linear interpolation between ``stops`` (rows
    ``[value, R, G, B]``, values ascending); NaN -> grey, values outside the stops are clamped."""
    v = np.asarray(values, dtype=np.float64)
    out = np.empty((len(v), 3), dtype=np.uint8)
    finite = np.isfinite(v)
    for c in range(3):
        out[finite, c] = np.round(np.interp(v[finite], stops[:, 0], stops[:, c + 1])).astype(np.uint8)
    out[~finite] = LAYER_COLOURS["unscored"]
    return out


def box_segments(boxes: np.ndarray, dynamic: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Line segments drawing ``boxes (K,7)`` (sensor frame) in one node.

    dynamic: (K,) bool, full wireframe (12 edges) plus a heading tick from the centre to the front
    face; otherwise corner brackets (a quarter of each edge at both ends). colours: (K,3) uint8.
    Returns ``points (S,2,3) float32`` and ``colors (S,2,3) uint8``.
    """
    from sfl_core.ops.boxes import box_corners

    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    dynamic = np.asarray(dynamic, dtype=bool)
    if len(boxes) == 0:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    corners = box_corners(boxes)  # (K, 8, 3)
    edges = corners[:, _EDGES]  # (K, 12, 2, 3)
    front = corners[:, [0, 1, 4, 5]].mean(axis=1)  # (K, 3)
    heading = np.stack([boxes[:, :3], front], axis=1)[:, None]  # (K, 1, 2, 3)
    full = np.concatenate([edges, heading], axis=1)[dynamic]  # (D, 13, 2, 3)
    e = edges[~dynamic]  # (S, 12, 2, 3)
    a, b = e[:, :, 0], e[:, :, 1]
    brackets = np.concatenate([np.stack([a, a + _BRACKET * (b - a)], axis=2),
                               np.stack([b, b + _BRACKET * (a - b)], axis=2)], axis=1)  # (S, 24, 2, 3)
    points = np.concatenate([full.reshape(-1, 2, 3), brackets.reshape(-1, 2, 3)]).astype(np.float32)
    cols = np.concatenate([np.repeat(colours[dynamic], 13, axis=0), np.repeat(colours[~dynamic], 24, axis=0)])
    return points, np.repeat(cols[:, None, :], 2, axis=1).astype(np.uint8)


def flow_segments(pc1: np.ndarray, flow: np.ndarray, moving: np.ndarray | None, budget: int,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Flow vectors of the moving rows (``moving (N,) bool``), at most ``budget`` of them drawn
    evenly at random (seeded): ``pc1 (N,3)`` -> ``pc1 + flow``. The other rows move with the ego
    motion, which the warped layer shows; their arrows would hide the movers. Returns ``points
    (S,2,3) float32`` and ``colors (S,2,3) uint8``."""
    ok = np.isfinite(pc1).all(axis=1) & np.isfinite(flow).all(axis=1)
    mov = ok & (moving if moving is not None else np.zeros(len(pc1), bool))
    rows = np.flatnonzero(mov)
    if len(rows) > budget:
        rows = np.sort(np.random.default_rng(seed).choice(rows, budget, replace=False))
    start = pc1[rows].astype(np.float32)
    points = np.stack([start, start + flow[rows].astype(np.float32)], axis=1)
    cols = np.tile(np.array(LAYER_COLOURS["flow_moving"], np.uint8), (len(rows), 1))
    return points, np.repeat(cols[:, None, :], 2, axis=1)


def legend_html(threshold: float, has_epe: bool, mode: str = "layer", network: str | None = None) -> str:
    """The colour legend: layer swatches (with the network's when evaluation ``network`` is shown),
    the P_M scale with the J mark, the EPE scale, and the scale of the source colouring ``mode``
    when it is ``motion``, ``residual`` or ``disagreement``."""

    def gradient(stops: np.ndarray, top: float) -> str:
        parts = [f"rgb({int(r)},{int(g)},{int(b)}) {100 * v / top:.0f}%" for v, r, g, b in stops]
        return f"linear-gradient(to right, {', '.join(parts)})"

    def swatch(name: str, label: str) -> str:
        r, g, b = LAYER_COLOURS[name]
        return (f'<span style="display:inline-block;width:10px;height:10px;background:rgb({r},{g},{b});'
                f'margin:0 3px 0 8px"></span>{html.escape(label)}')

    bar = "height:10px;border-radius:2px;margin:2px 0"
    j = max(0.0, min(1.0, float(threshold)))
    out = [
        '<div style="font-size:12px;line-height:1.5">',
        swatch("source", "source") + swatch("target", "target") + swatch("warped", "warped") + "<br>"
        + swatch("preview", "preview") + swatch("preview_dynamic", "moving rows")
        + (swatch("network", f"network ({network})") if network else ""),
        f'<div style="margin-top:4px">boxes: P<sub>M</sub> 0 &rarr; 1, dynamic when P<sub>M</sub> &ge; J = {j:.2f} '
        "(full wireframe; static = corner brackets)</div>",
        f'<div style="position:relative;{bar};background:{gradient(PM_STOPS, 1.0)}">'
        f'<div style="position:absolute;left:{100 * j:.1f}%;top:-2px;width:2px;height:14px;background:#000"></div></div>',
        '<div style="display:flex;justify-content:space-between"><span>0</span><span>0.5</span><span>1</span></div>',
    ]
    if has_epe:
        out += [
            "<div>source colours = EPE (m), when ground truth exists</div>",
            f'<div style="{bar};background:{gradient(EPE_STOPS, 0.5)}"></div>',
            '<div style="display:flex;justify-content:space-between"><span>0</span><span>0.05</span>'
            "<span>0.25</span><span>&ge; 0.5</span></div>",
        ]
    if mode == "motion":
        out += [
            "<div>source colours = motion beyond the ego motion (m/frame); grey = static (&lt; 0.05)</div>",
            f'<div style="{bar};background:{gradient(MOTION_STOPS, 2.0)}"></div>',
            '<div style="display:flex;justify-content:space-between"><span>0.05</span><span>0.5</span>'
            "<span>1</span><span>&ge; 2</span></div>",
        ]
    elif mode == "disagreement":
        out += [
            "<div>source colours = distance between the network's flow and the labels' (m): where they disagree</div>",
            f'<div style="{bar};background:{gradient(EPE_STOPS, 0.5)}"></div>',
            '<div style="display:flex;justify-content:space-between"><span>0</span><span>0.05</span>'
            "<span>0.25</span><span>&ge; 0.5</span></div>",
        ]
    elif mode == "residual":
        out += [
            "<div>source colours = distance of the warped row to the target (m): where the fit does not explain the scan</div>",
            f'<div style="{bar};background:{gradient(EPE_STOPS, 0.5)}"></div>',
            '<div style="display:flex;justify-content:space-between"><span>0</span><span>0.05</span>'
            "<span>0.25</span><span>&ge; 0.5</span></div>",
        ]
    out.append("</div>")
    return "".join(out)


@dataclass(frozen=True, eq=False)
class PairScene:
    """What the viewer draws for one pair.

    project / pair_id / name: which pair; fit_id: its current fit (None = not labelled).
    pc1: (N,3) float32 source scan, every row of its file, sensor frame 1 (lidar, z up).
    pc2: (M,3) float32 target scan, sensor frame 2.
    fit: the current :class:`~sfl_core.labeller.fit.MotionFit` or None.
    ground1: (N,) bool fitted ground of the source, or None.
    gt_flow: (N,3) float32 ground-truth flow (frame 1 -> frame 2 positions), or None.
    dt: seconds between the two scans when the pair knows them, else None.
    capture: the pair's per-row capture times ``(time1, time2, dt)`` when its scans record them
    (:func:`~sfl_core.labeller.capture.capture_times`), else None: the edits refit fast boxes with them.
    tracker: a :class:`~sfl_core.quality.QualityTracker` of the pair while it is edited (the
    residual colours then reuse its distances), or None.
    """

    project: str
    pair_id: int
    name: str
    pc1: np.ndarray
    pc2: np.ndarray
    fit: Any = None
    fit_id: int | None = None
    ground1: np.ndarray | None = None
    gt_flow: np.ndarray | None = None
    dt: float | None = None
    tracker: Any = None
    capture: Any = None

    @cached_property
    def motion_speed(self) -> np.ndarray | None:
        """(N,) float32 each row's motion beyond the fit's ego motion (m per frame; NaN where not
        finite), or None without a fit."""
        if self.fit is None:
            return None
        from sfl_core.frames import apply_transform

        p = self.pc1.astype(np.float64)
        return np.linalg.norm(self.fit.flow - (apply_transform(self.fit.ego_T, p) - p), axis=1).astype(np.float32)

    @cached_property
    def residual(self) -> np.ndarray | None:
        """(N,) float32 each warped row's distance (m, capped at :data:`RESIDUAL_CAP`) to the
        nearest target row: where the fit does not explain the scan (NaN where not finite), or
        None without a fit."""
        if self.fit is None:
            return None
        if self.tracker is not None:  # an edited fit: only the rows an edit moved are queried again
            return np.minimum(self.tracker.distances(self.fit), RESIDUAL_CAP).astype(np.float32)
        from sfl_core.quality import target_distance

        warped = self.pc1.astype(np.float64) + self.fit.flow.astype(np.float64)
        ok = np.isfinite(warped).all(axis=1)
        out = np.full(len(warped), np.nan, np.float32)
        out[ok] = target_distance(warped[ok], self.pc2, cap_m=RESIDUAL_CAP)
        return out

    @property
    def epe(self) -> np.ndarray | None:
        """(N,) float32 per-point end-point error of the fit against the ground truth (NaN where
        either is not finite), or None without a fit or ground truth."""
        if self.fit is None or self.gt_flow is None:
            return None
        return np.linalg.norm(self.fit.flow - self.gt_flow, axis=1).astype(np.float32)


def load_pair_scene(store, pair_id: int) -> PairScene:
    """Read pair ``pair_id`` of ``store`` with its current fit (scans verified against their
    checksums). :class:`~app.errors.PairNotFound`, ``FileNotFoundError``,
    :class:`~app.errors.FileChanged` as the labelling step raises them;
    :class:`~app.errors.ConflictError` when the fit does not match the scan."""
    from app.pair_io import read_fit_files, read_pair
    from sfl_core.labeller.capture import capture_times

    pair = read_pair(store.pairs.source(pair_id))
    row = store.pairs.get(pair_id)
    fit = ground1 = None
    fit_row = row["fit"]
    if fit_row is not None and fit_row["state"] == "ok" and fit_row["path"]:
        ground_file = store.project_file(fit_row["ground_path"]) if fit_row["ground_path"] else None
        fit, ground1 = read_fit_files(store.project_file(fit_row["path"]), ground_file, n_rows=len(pair.pc1),
                                      what=f"the fit of pair {pair_id}")
    return PairScene(
        project=store.name, pair_id=int(pair_id), name=row["name"], pc1=pair.pc1, pc2=pair.pc2, fit=fit,
        fit_id=row["fit_id"] if fit is not None else None,
        ground1=ground1 if ground1 is not None else pair.ground1,
        gt_flow=pair.flow if pair.has_gt else None,
        dt=_interval(pair.timestamps), capture=capture_times(pair),
    )


def _interval(timestamps) -> float | None:
    """Seconds from the first scan to the second, or None when unknown or not positive."""
    if timestamps is None or len(timestamps) != 2:
        return None
    dt = float(timestamps[1]) - float(timestamps[0])
    return dt if np.isfinite(dt) and dt > 0 else None


def even_subsample(mask: np.ndarray, limit: int) -> np.ndarray:
    """Rows where ``mask`` holds, at most ``limit`` of them, evenly spaced in file order."""
    rows = np.flatnonzero(mask)
    if len(rows) <= limit:
        return rows
    return rows[np.linspace(0, len(rows) - 1, limit).round().astype(np.int64)]
