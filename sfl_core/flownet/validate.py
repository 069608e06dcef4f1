"""Scoring a flow against a pair's ground truth, per pair and pooled over pairs.

:func:`pair_metrics` is the benchmark protocol (the one ``app.labelling.fit_metrics`` applies to
every fit): the scoring mask is :func:`~sfl_core.metrics.evaluation_mask` of the source scan with
the *pair's own* ground (|x|, |y| < 35 m, sensor frame, not ground, finite), the real second scan
is the target, and the metrics are :func:`~sfl_core.metrics.scene_flow_metrics` with the pair's
dynamic mask, and the Argoverse 2 challenge metric (ego-compensated with the pair's ego motion)
when its ground truth has classes. :func:`pool_metrics` summarises several pairs: the mean over
pairs of each per-pair figure, and the challenge metric pooled point by point (bucket sums added,
as ``sfl status`` pools a project).
"""

from __future__ import annotations

import math

import numpy as np

from ..metrics import BucketTable, challenge_metrics, evaluation_mask, scene_flow_metrics, summarise
from ..types import ScanPair

#: The per-pair figures :func:`pool_metrics` averages (when present).
MEAN_KEYS: tuple[str, ...] = (
    "epe3d", "acc3d_strict", "acc3d_relax", "outliers", "epe_dynamic", "epe_static", "epe_threeway",
    "epe_fg_dynamic", "epe_fg_static", "epe_bg_static",
)


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def pair_metrics(pair: ScanPair, flow: np.ndarray, *, rows: np.ndarray | None = None) -> dict:
    """Every metric of ``flow (N, 3)`` against ``pair.flow`` on the benchmark mask (module docstring).

    rows: (N,) bool, score only these rows of the mask (e.g. the rows a quick validation
    predicted). Returns the flat floats of ``scene_flow_metrics`` (NaN as None), plus
    ``buckets`` / ``threeway_buckets`` (the challenge's sums) when the pair has classes and its ego
    motion, and ``flow_kind``. ``ValueError`` when the pair has no flow.
    """
    if pair.flow is None:
        raise ValueError(f"pair {pair.name or pair.source} has no flow to score against")
    flow = np.asarray(flow)
    if flow.shape != pair.pc1.shape:
        raise ValueError(f"pair {pair.name}: the flow has shape {flow.shape}, the source scan {pair.pc1.shape}")
    mask = evaluation_mask(pair.pc1, ground=pair.ground1)
    if rows is not None:
        mask = mask & np.asarray(rows, dtype=bool)
    ego_flow = pair.ego_flow if pair.classes is not None and pair.has_gt else None
    classes = pair.classes if pair.dynamic is not None or ego_flow is not None else None
    out: dict = {k: _finite(v) for k, v in scene_flow_metrics(flow, pair.flow, mask=mask, dynamic=pair.dynamic,
                                                              classes=classes, ego_flow=ego_flow).items()}
    if ego_flow is not None:
        challenge = challenge_metrics(flow, pair.flow, pair.classes, ego_flow=ego_flow, mask=mask)
        out["buckets"], out["threeway_buckets"] = challenge["buckets"], challenge["threeway_buckets"]
    out["flow_kind"] = pair.flow_kind
    return out


def pool_metrics(per_pair: list[dict]) -> dict:
    """Summary of several :func:`pair_metrics` results: ``pairs`` (count), the mean of each
    :data:`MEAN_KEYS` figure over the pairs that have it (None when none has), ``n`` (points
    scored, summed), and, when some pair has the challenge's sums, ``mdyn``, ``dyn_<class>`` and
    ``threeway`` from those sums pooled point by point (``challenge_pairs`` says over how many)."""
    out: dict = {"pairs": len(per_pair), "n": float(sum(m.get("n") or 0.0 for m in per_pair))}
    for key in MEAN_KEYS:
        values = [m[key] for m in per_pair if m.get(key) is not None]
        out[key] = float(np.mean(values)) if values else None
    with_buckets = [m for m in per_pair if m.get("buckets")]
    if with_buckets:
        table = three = None
        for m in with_buckets:
            t, t3 = BucketTable.from_dict(m["buckets"]), BucketTable.from_dict(m["threeway_buckets"])
            table, three = (t, t3) if table is None else (table + t, three + t3)
        s = summarise(table, three)
        out["mdyn"] = _finite(s["mdyn"])
        for name, v in s["classes"].items():
            if name != "BACKGROUND":
                out[f"dyn_{name.lower()}"] = _finite(v["dynamic"])
        out["threeway"] = {k: _finite(v) for k, v in s["threeway"].items()}
        out["challenge_pairs"] = len(with_buckets)
    return out
