"""Scene flow metrics and the scoring protocol.

Per point, with e = ||pred - gt|| (metres) and rel = e / (||gt|| + 1e-4):

    EPE3D     mean of e
    Acc3DS    fraction with e < 0.05 or rel < 0.05   (strict accuracy)
    Acc3DR    fraction with e < 0.10 or rel < 0.10   (relaxed accuracy)
    Outliers  fraction with e > 0.30 or rel > 0.10

All comparisons are strict, as written. Flow is in metres per frame pair, in the frame of the source
scan's points (for pairs whose flow includes ego motion, pred must include it too).

Splits (Argoverse 2 style): ``dynamic`` gives EPE on moving and static points; with ``classes``
(background = -1, foreground = classes >= 0) it gives the three-way EPE, the mean of the EPE on
foreground-dynamic, foreground-static and background-static points. Background points marked
dynamic fall in none of the three buckets. With the ground-truth ego flow as well, the three-way
EPE is the challenge's own (split by ego-compensated speed at 0.05 m/frame, over the scored
meta-classes) and the challenge metric joins in (:mod:`sfl_core.metrics.bucketed`).
"""

from __future__ import annotations

import math

import numpy as np

_REL_EPS = 1e-4


def _check_vectors(name: str, arr: object, shape: tuple[int, ...]) -> np.ndarray:
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"{name} must be a numpy array of shape {shape}, got {type(arr).__name__}")
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def _check_mask(name: str, arr: object, n: int) -> np.ndarray | None:
    if arr is None:
        return None
    arr = _check_vectors(name, arr, (n,))
    if arr.dtype != np.bool_:
        raise ValueError(f"{name} must be a bool array, got dtype {arr.dtype}")
    return arr


def _mean(values: np.ndarray, mask: np.ndarray) -> float:
    n = int(np.count_nonzero(mask))
    return float(values[mask].mean()) if n else math.nan


def scene_flow_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    dynamic: np.ndarray | None = None,
    classes: np.ndarray | None = None,
    ego_flow: np.ndarray | None = None,
) -> dict[str, float]:
    """Score a predicted flow against the ground truth.

    pred, gt: (N,3) float flow vectors, metres, same frame.
    mask: (N,) bool, the points to score (None = all), e.g. from :func:`evaluation_mask`.
    dynamic: (N,) bool, points that move in the world; adds ``epe_dynamic``, ``epe_static``,
        ``n_dynamic`` and ``n_static``.
    classes: (N,) int, semantic class, background = -1; needs ``dynamic``; adds ``epe_fg_dynamic``,
        ``epe_fg_static``, ``epe_bg_static`` (and their ``n_`` counts) and ``epe_threeway``, the
        mean of those three that are not empty.
    ego_flow: (N,3) the ground-truth ego flow (``ego_T @ p - p``; zeros for ego-compensated
        pairs); with ``classes`` (Argoverse 2 challenge ids) the three-way EPE above is the
        challenge's (foreground / background meta-classes, ego-compensated speed above or below
        0.05 m/frame; its ``epe_fg_*`` / ``epe_bg_static`` / ``n_`` keys follow that split) and
        the challenge metric is added: ``mdyn`` (mean dynamic normalised EPE), ``dyn_car``,
        ``dyn_other_vehicles``, ``dyn_pedestrian``, ``dyn_wheeled_vru`` (each meta-class's
        dynamic normalised EPE) and ``static_<meta-class>`` (its static EPE).

    Returns floats: ``epe3d``, ``acc3d_strict``, ``acc3d_relax``, ``outliers``, ``n`` (points
    scored) and ``n_invalid`` (masked-in rows left out because pred or gt is not finite), plus the
    split keys above. An empty subset gives NaN for its metrics, never an exception.
    """
    if not isinstance(pred, np.ndarray) or pred.ndim != 2 or pred.shape[1] != 3:
        raise ValueError(f"pred must be an (N, 3) array, got {getattr(pred, 'shape', type(pred).__name__)}")
    n_rows = pred.shape[0]
    gt = _check_vectors("gt", gt, (n_rows, 3))
    mask = _check_mask("mask", mask, n_rows)
    dynamic = _check_mask("dynamic", dynamic, n_rows)
    if classes is not None:
        classes = _check_vectors("classes", classes, (n_rows,))
        if classes.dtype.kind not in "iu":
            raise ValueError(f"classes must be an integer array (background = -1), got dtype {classes.dtype}")
        if dynamic is None and ego_flow is None:
            raise ValueError("classes was given without dynamic or ego_flow; the three-way EPE needs one of them")
    if not (np.issubdtype(pred.dtype, np.floating) and np.issubdtype(gt.dtype, np.floating)):
        raise ValueError(f"pred and gt must be float arrays, got {pred.dtype} and {gt.dtype}")

    selected = np.ones(n_rows, dtype=bool) if mask is None else mask.copy()
    finite = np.isfinite(pred).all(axis=1) & np.isfinite(gt).all(axis=1)
    n_invalid = int(np.count_nonzero(selected & ~finite))
    selected &= finite

    p64 = np.where(finite[:, None], pred, 0.0).astype(np.float64)
    g64 = np.where(finite[:, None], gt, 0.0).astype(np.float64)
    epe = np.linalg.norm(p64 - g64, axis=1)  # (N,)
    rel = epe / (np.linalg.norm(g64, axis=1) + _REL_EPS)

    out: dict[str, float] = {
        "epe3d": _mean(epe, selected),
        "acc3d_strict": _mean(((epe < 0.05) | (rel < 0.05)).astype(np.float64), selected),
        "acc3d_relax": _mean(((epe < 0.10) | (rel < 0.10)).astype(np.float64), selected),
        "outliers": _mean(((epe > 0.30) | (rel > 0.10)).astype(np.float64), selected),
        "n": float(np.count_nonzero(selected)),
        "n_invalid": float(n_invalid),
    }
    if dynamic is not None:
        dyn = selected & dynamic
        sta = selected & ~dynamic
        out["epe_dynamic"] = _mean(epe, dyn)
        out["epe_static"] = _mean(epe, sta)
        out["n_dynamic"] = float(np.count_nonzero(dyn))
        out["n_static"] = float(np.count_nonzero(sta))
    if classes is not None and ego_flow is not None:
        from .bucketed import bucketed_epe, mean_dynamic, threeway_table

        ego_flow = _check_vectors("ego_flow", ego_flow, (n_rows, 3))
        table = bucketed_epe(pred, gt, classes, ego_flow=ego_flow, mask=selected)
        out["mdyn"] = mean_dynamic(table)
        for name, (static, dyn) in table.scores().items():
            if name != "BACKGROUND":
                out[f"dyn_{name.lower()}"] = dyn
            out[f"static_{name.lower()}"] = static
        three = threeway_table(pred, gt, classes, ego_flow=ego_flow, mask=selected)
        for key, (g, b) in {"fg_dynamic": (1, 1), "fg_static": (1, 0), "bg_static": (0, 0)}.items():
            n = int(three.count[g, b])
            out[f"epe_{key}"] = float(three.epe[g, b] / n) if n else math.nan
            out[f"n_{key}"] = float(n)
        parts = [out[f"epe_{k}"] for k in ("fg_dynamic", "fg_static", "bg_static") if not math.isnan(out[f"epe_{k}"])]
        out["epe_threeway"] = float(np.mean(parts)) if parts else math.nan
    elif classes is not None:
        fg = classes >= 0
        buckets = {
            "fg_dynamic": selected & fg & dynamic,
            "fg_static": selected & fg & ~dynamic,
            "bg_static": selected & ~fg & ~dynamic,
        }
        parts = []
        for key, sel in buckets.items():
            out[f"epe_{key}"] = _mean(epe, sel)
            out[f"n_{key}"] = float(np.count_nonzero(sel))
            if not math.isnan(out[f"epe_{key}"]):
                parts.append(out[f"epe_{key}"])
        out["epe_threeway"] = float(np.mean(parts)) if parts else math.nan
    return out


def evaluation_mask(points: np.ndarray, *, ground: np.ndarray | None, limit: float = 35.0) -> np.ndarray:
    """Return the scoring mask ``(N,) bool``: |x| < limit and |y| < limit, not ground, finite.

    points: (N,3) float, the source scan in its sensor frame (lidar frame: x forward, z up).
    ground: (N,) bool ground rows, or None when no ground is removed.
    limit: half-width of the square, metres.
    """
    if not isinstance(points, np.ndarray) or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array, got {getattr(points, 'shape', type(points).__name__)}")
    if not np.isfinite(limit) or limit <= 0:
        raise ValueError(f"limit must be a positive number of metres, got {limit!r}")
    ground = _check_mask("ground", ground, points.shape[0])
    keep = np.isfinite(points).all(axis=1)
    with np.errstate(invalid="ignore"):
        keep &= (np.abs(points[:, 0]) < limit) & (np.abs(points[:, 1]) < limit)
    if ground is not None:
        keep &= ~ground
    return keep


_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("epe3d", "EPE3D", "{:.4f}"),
    ("acc3d_strict", "AccS", "{:.4f}"),
    ("acc3d_relax", "AccR", "{:.4f}"),
    ("outliers", "Outl", "{:.4f}"),
    ("epe_dynamic", "EPEdyn", "{:.4f}"),
    ("epe_static", "EPEsta", "{:.4f}"),
    ("epe_threeway", "EPE3way", "{:.4f}"),
    ("n", "n", "{:.0f}"),
)


def format_metrics_table(rows: list[tuple[str, dict]]) -> str:
    """Format ``[(name, metrics dict), ...]`` as a plain-text table with fixed columns.

    Columns: EPE3D, AccS, AccR, Outl, EPEdyn, EPEsta, EPE3way, n; a key a row lacks prints "-",
    NaN prints "nan". Returns the lines joined by newlines (no trailing newline).
    """
    width = 10
    name_w = max([4] + [len(str(name)) for name, _ in rows])
    lines = ["name".ljust(name_w) + "".join(title.rjust(width) for _, title, _ in _COLUMNS)]
    lines.append("-" * len(lines[0]))
    for name, metrics in rows:
        cells = []
        for key, _, fmt in _COLUMNS:
            value = metrics.get(key)
            if value is None:
                cells.append("-")
            elif isinstance(value, float) and math.isnan(value):
                cells.append("nan")
            else:
                cells.append(fmt.format(float(value)))
        lines.append(str(name).ljust(name_w) + "".join(c.rjust(width) for c in cells))
    return "\n".join(lines)
