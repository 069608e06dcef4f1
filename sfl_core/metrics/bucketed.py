"""The Argoverse 2 scene flow challenge metric (bucketed normalised EPE) and its three-way EPE.

Both score ego-compensated flow: the ground-truth ego flow (``ego_T @ p - p``) is subtracted from
prediction and truth alike, so a point's speed is how fast it moves in the world, in metres per
frame. Points are split by meta-class (:data:`~sfl_core.metrics.classes.META_CLASSES`) and by
that speed into buckets with edges ``linspace(0, 2.0, 51)`` plus infinity (bucket 0, below
0.04 m/frame, is the static one). Per (meta-class, bucket), over every point of every frame:

    mean EPE             sum of ||pred - gt|| / count
    mean speed           sum of ||gt|| / count
    normalised error     mean EPE / mean speed          (dynamic buckets 1..51 only)

A meta-class's **static EPE** is its bucket-0 mean EPE; its **dynamic error** the mean of its
non-empty dynamic buckets' normalised errors (NaN when it has none). The **mean dynamic error**
(mDyn, what the challenge ranks by) is the mean of the foreground meta-classes' dynamic errors
that exist. A normalised error of 1 is what predicting no motion scores.

The **three-way EPE** splits points into BACKGROUND and FOREGROUND (every scored object class)
and by speed at 0.05 m/frame: foreground dynamic (FD), foreground static (FS) and background
static (BS) mean EPE, unnormalised, and their mean.

Frames accumulate by point count (:class:`BucketTable` sums add), as the official evaluator
(PyPI ``bucketed-scene-flow-eval``) accumulates them; the test suite checks both agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .classes import FOREGROUND_META, META_CLASSES, THREEWAY_META, meta_class_index, threeway_index

SPEED_EDGES: np.ndarray = np.concatenate([np.linspace(0.0, 2.0, 51), [np.inf]])
"""Bucket edges of the ego-compensated ground-truth speed, metres per frame (52 edges, 51 buckets)."""
THREEWAY_EDGES: np.ndarray = np.array([0.0, 0.05, np.inf])
"""The three-way EPE's static / dynamic split, metres per frame."""


@dataclass(frozen=True, eq=False)
class BucketTable:
    """Sums per (group, speed bucket) over the points scored so far; ``a + b`` pools two tables.

    groups: the names of the rows (the meta-classes); edges: the (B+1,) bucket edges.
    epe, speed: (G, B) float64 sums of the end-point error and of the ground-truth speed; count:
    (G, B) int64 points.
    """

    groups: tuple[str, ...]
    edges: np.ndarray
    epe: np.ndarray
    speed: np.ndarray
    count: np.ndarray

    def __post_init__(self) -> None:
        shape = (len(self.groups), len(self.edges) - 1)
        for name in ("epe", "speed", "count"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")

    @classmethod
    def empty(cls, groups: tuple[str, ...] = tuple(META_CLASSES), edges: np.ndarray = SPEED_EDGES) -> "BucketTable":
        """A table with nothing scored."""
        shape = (len(groups), len(edges) - 1)
        return cls(tuple(groups), np.asarray(edges, dtype=np.float64), np.zeros(shape), np.zeros(shape),
                   np.zeros(shape, dtype=np.int64))

    def __add__(self, other: "BucketTable") -> "BucketTable":
        if self.groups != other.groups or not np.array_equal(self.edges, other.edges):
            raise ValueError("only tables with the same groups and bucket edges add up")
        return BucketTable(self.groups, self.edges, self.epe + other.epe, self.speed + other.speed,
                           self.count + other.count)

    def mean_epe(self) -> np.ndarray:
        """(G, B) mean EPE per cell, NaN where empty."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count > 0, self.epe / self.count, np.nan)

    def mean_speed(self) -> np.ndarray:
        """(G, B) mean ground-truth speed per cell, NaN where empty."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count > 0, self.speed / self.count, np.nan)

    def normalised(self) -> np.ndarray:
        """(G, B): bucket 0 as mean EPE, the dynamic buckets as mean EPE / mean speed; NaN where empty."""
        out = self.mean_epe()
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, 1:] = out[:, 1:] / self.mean_speed()[:, 1:]
        return out

    def scores(self, *, normalised: bool = True) -> dict[str, tuple[float, float]]:
        """``{group: (static EPE, dynamic error)}``; the dynamic error is the mean over the
        group's non-empty dynamic buckets (normalised, or plain mean EPE), NaN when none."""
        m = self.normalised() if normalised else self.mean_epe()
        out = {}
        for g, name in enumerate(self.groups):
            dyn = m[g, 1:][np.isfinite(m[g, 1:])]
            out[name] = (float(m[g, 0]), float(dyn.mean()) if len(dyn) else math.nan)
        return out

    def to_dict(self) -> dict:
        """JSON-ready sums of the non-empty cells: ``{"groups", "edges", "cells": [[g, b, epe, speed, n], ...]}``."""
        g, b = np.nonzero(self.count)
        cells = [[int(i), int(j), float(self.epe[i, j]), float(self.speed[i, j]), int(self.count[i, j])]
                 for i, j in zip(g, b)]
        edges = [float(e) if np.isfinite(e) else "inf" for e in self.edges]
        return {"groups": list(self.groups), "edges": edges, "cells": cells}

    @classmethod
    def from_dict(cls, d: dict) -> "BucketTable":
        """Inverse of :meth:`to_dict`."""
        edges = np.array([np.inf if e == "inf" else float(e) for e in d["edges"]])
        out = cls.empty(tuple(d["groups"]), edges)
        for i, j, e, s, n in d["cells"]:
            out.epe[i, j], out.speed[i, j], out.count[i, j] = e, s, n
        return out


def _split(pred, gt, ego_flow, mask, what: str):
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 2 or pred.shape[1] != 3 or gt.shape != pred.shape:
        raise ValueError(f"{what}: pred and gt must both be (N, 3), got {pred.shape} and {gt.shape}")
    if ego_flow is not None:
        ego = np.asarray(ego_flow, dtype=np.float64)
        if ego.shape != gt.shape:
            raise ValueError(f"{what}: ego_flow must be (N, 3) like gt, got {ego.shape}")
        pred, gt = pred - ego, gt - ego
    keep = np.isfinite(pred).all(axis=1) & np.isfinite(gt).all(axis=1)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != keep.shape or mask.dtype != np.bool_:
            raise ValueError(f"{what}: mask must be a ({len(keep)},) bool array")
        keep &= mask
    epe = np.linalg.norm(pred - gt, axis=1)
    speed = np.linalg.norm(gt, axis=1)
    return keep, epe, speed


def _table(group: np.ndarray, keep: np.ndarray, epe: np.ndarray, speed: np.ndarray, groups: tuple[str, ...],
           edges: np.ndarray) -> BucketTable:
    rows = keep & (group >= 0)
    bucket = np.searchsorted(edges, speed[rows], side="right") - 1  # edges[b] <= speed < edges[b + 1]
    g = group[rows]
    B = len(edges) - 1
    cell = g * B + bucket
    size = len(groups) * B
    return BucketTable(
        groups, edges,
        np.bincount(cell, weights=epe[rows], minlength=size).reshape(len(groups), B),
        np.bincount(cell, weights=speed[rows], minlength=size).reshape(len(groups), B),
        np.bincount(cell, minlength=size).astype(np.int64).reshape(len(groups), B),
    )


def bucketed_epe(pred: np.ndarray, gt: np.ndarray, classes: np.ndarray, *, ego_flow: np.ndarray | None = None,
                 mask: np.ndarray | None = None) -> BucketTable:
    """The challenge metric's sums for one frame (module docstring); add tables to pool frames.

    pred, gt: (N,3) flow, metres per frame, source frame (with the ego motion when ``ego_flow``
    is given, which is then subtracted from both; ego-compensated already when it is None).
    classes: (N,) int class ids (:data:`~sfl_core.metrics.classes.AV2_CATEGORIES`).
    mask: (N,) bool rows to score, e.g. :func:`~sfl_core.metrics.evaluation_mask` (the 35 m box,
    ground removed). Rows with a non-finite pred or gt are left out.
    """
    keep, epe, speed = _split(pred, gt, ego_flow, mask, "bucketed_epe")
    return _table(meta_class_index(classes), keep, epe, speed, tuple(META_CLASSES), SPEED_EDGES)


def mean_dynamic(table: BucketTable) -> float:
    """mDyn: the mean of the foreground meta-classes' dynamic errors that exist (NaN when none does)."""
    scores = table.scores()
    values = [scores[m][1] for m in FOREGROUND_META if m in scores and math.isfinite(scores[m][1])]
    return float(np.mean(values)) if values else math.nan


def threeway_table(pred: np.ndarray, gt: np.ndarray, classes: np.ndarray, *, ego_flow: np.ndarray | None = None,
                   mask: np.ndarray | None = None) -> BucketTable:
    """The three-way EPE's sums for one frame (BACKGROUND / FOREGROUND x static / dynamic at 0.05 m/frame)."""
    keep, epe, speed = _split(pred, gt, ego_flow, mask, "threeway_table")
    return _table(threeway_index(classes), keep, epe, speed, tuple(THREEWAY_META), THREEWAY_EDGES)


def threeway_scores(table: BucketTable) -> dict[str, float]:
    """``{"fd", "fs", "bs", "mean"}`` of a :func:`threeway_table` (mean over those that exist)."""
    s = table.scores(normalised=False)
    fd, fs, bs = s["FOREGROUND"][1], s["FOREGROUND"][0], s["BACKGROUND"][0]
    parts = [v for v in (fd, fs, bs) if math.isfinite(v)]
    return {"fd": fd, "fs": fs, "bs": bs, "mean": float(np.mean(parts)) if parts else math.nan}


def challenge_metrics(pred: np.ndarray, gt: np.ndarray, classes: np.ndarray, *, ego_flow: np.ndarray | None = None,
                      mask: np.ndarray | None = None) -> dict:
    """Everything the challenge reports for one frame, JSON-ready: ``mdyn``, ``classes`` ({meta-class:
    {"static", "dynamic"}}), ``threeway`` ({"fd", "fs", "bs", "mean"}) and the two tables' sums
    (``buckets``, ``threeway_buckets``, :meth:`BucketTable.to_dict`) to pool with other frames."""
    table = bucketed_epe(pred, gt, classes, ego_flow=ego_flow, mask=mask)
    three = threeway_table(pred, gt, classes, ego_flow=ego_flow, mask=mask)
    return summarise(table, three)


def summarise(table: BucketTable, three: BucketTable) -> dict:
    """The report of :func:`challenge_metrics` for tables pooled over any number of frames."""
    return {
        "mdyn": mean_dynamic(table),
        "classes": {k: {"static": v[0], "dynamic": v[1]} for k, v in table.scores().items()},
        "threeway": threeway_scores(three),
        "buckets": table.to_dict(), "threeway_buckets": three.to_dict(),
    }
