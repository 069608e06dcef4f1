"""Soft (differentiable) membership of points in oriented boxes, dense and sparse.

For point ``p`` and box ``b = [cx, cy, cz, l, w, h, yaw]`` (layout in :mod:`sfl_core.ops.boxes`),
with box-frame coordinates ``q = R(yaw)^T (p - c)`` and size ``s = (l, w, h)``::

    w_b(p) = prod over x, y, z of [ sigmoid(alpha (q + s/2)) - sigmoid(alpha (q - s/2)) ]

the smoothed indicator of the box used by RSF and 3DSFLabelling: about 1 well inside, 1/2 per
axis on a face, about 0 outside, with the edge width set by the slope ``alpha`` (1/metres; RSF
uses ``alpha = 8``). Each factor is evaluated as ``sigmoid(a) sigmoid(-b) (1 - exp(-alpha s))``,
an exact rewrite of the difference that keeps its relative precision far outside the box.

Both variants are differentiable with respect to the boxes (centre, size, yaw) and alpha; the
sparse one evaluates only each box's candidate points (from :func:`box_candidates`, recomputed
when the boxes have moved by more than the margin) and matches the dense one on them exactly.

This module imports torch at load time; ``sfl_core.ops`` does not re-export it. Use
``from sfl_core.ops.membership import soft_membership_sparse, box_candidates``.
"""

from __future__ import annotations

import numpy as np
import torch

from .boxes import _as_tree, _check_boxes, _check_margin, _pairs

__all__ = ["soft_membership_dense", "soft_membership_sparse", "soft_membership_gathered", "box_candidates"]


def _check_box_tensor(boxes) -> torch.Tensor:
    if not isinstance(boxes, torch.Tensor):
        raise ValueError(f"boxes must be a torch tensor of shape (K, 7), got {type(boxes).__name__}")
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes must have shape (K, 7) = [cx, cy, cz, l, w, h, yaw], got {tuple(boxes.shape)}")
    if not boxes.is_floating_point():
        raise ValueError(f"boxes must be a floating-point tensor, got {boxes.dtype}")
    return boxes


def _as_points(points, like: torch.Tensor) -> torch.Tensor:
    pts = torch.as_tensor(points, dtype=like.dtype, device=like.device)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(pts.shape)}")
    return pts


def _as_alpha(alpha, boxes: torch.Tensor) -> torch.Tensor:
    """Alpha as a (K, 1) tensor broadcastable against (K, P)."""
    a = torch.as_tensor(alpha, dtype=boxes.dtype, device=boxes.device)
    k = boxes.shape[0]
    if a.ndim == 0:
        a = a.expand(k)
    if a.shape != (k,):
        raise ValueError(f"alpha must be a positive float or a (K,) = ({k},) tensor, got shape {tuple(a.shape)}")
    if not bool(torch.all(a.detach() > 0)):
        raise ValueError("alpha must be positive (it is the sigmoid slope, in 1/metres)")
    return a[:, None]


def _membership(q: torch.Tensor, boxes: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Soft membership from box-frame offsets ``q (K, P, 3)`` (before rotation), ``(K, P)``."""
    yaw = boxes[:, 6:7]  # (K, 1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    local = torch.stack(
        [c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1], q[..., 2]], dim=-1
    )  # (K, P, 3)
    half = 0.5 * boxes[:, None, 3:6]  # (K, 1, 3)
    a = alpha[..., None]  # (K, 1, 1)
    lo = torch.sigmoid(a * (local + half))  # (K, P, 3)
    hi = torch.sigmoid(-a * (local - half))
    width = -torch.expm1(-a * 2.0 * half)  # (K, 1, 3), 1 - exp(-alpha s)
    f = lo * hi * width  # (K, P, 3)
    # An explicit product has a cheaper backward than prod(), which goes through cumprod.
    return f[..., 0] * f[..., 1] * f[..., 2]


def soft_membership_dense(points, boxes: torch.Tensor, alpha) -> torch.Tensor:
    """Soft membership of every point in every box (reference implementation, O(K N) memory).

    points: (N, 3) tensor or array, sensor frame (cast to ``boxes``' dtype and device).
    boxes: (K, 7) float tensor ``[cx, cy, cz, l, w, h, yaw]``, may require grad.
    alpha: positive float or (K,) tensor, sigmoid slope in 1/metres.
    Returns (K, N) tensor in [0, 1].
    """
    boxes = _check_box_tensor(boxes)
    pts = _as_points(points, boxes)
    a = _as_alpha(alpha, boxes)
    q = pts[None, :, :] - boxes[:, None, :3]  # (K, N, 3)
    return _membership(q, boxes, a)


def soft_membership_sparse(points, boxes: torch.Tensor, alpha, candidates: torch.Tensor) -> torch.Tensor:
    """Soft membership of each box's candidate points only.

    points: (N, 3) tensor or array, sensor frame. boxes: (K, 7) float tensor, may require grad.
    alpha: positive float or (K,) tensor. candidates: (K, P) integer tensor (or array) of point
    indices; the padding values -1 and N give 0 there (and no gradient).
    Returns (K, P) tensor; ``out[k, j] == soft_membership_dense(...)[k, candidates[k, j]]``.
    """
    boxes = _check_box_tensor(boxes)
    pts = _as_points(points, boxes)
    a = _as_alpha(alpha, boxes)
    cand = torch.as_tensor(candidates, device=boxes.device)
    k, n = boxes.shape[0], pts.shape[0]
    if cand.ndim != 2 or cand.shape[0] != k:
        raise ValueError(f"candidates must have shape (K, P) with K = {k}, got {tuple(cand.shape)}")
    if cand.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"candidates must be an integer tensor, got {cand.dtype}")
    cand = cand.long()
    pad = (cand == -1) | (cand == n)
    if bool(torch.any(((cand < 0) | (cand >= n)) & ~pad)):
        raise ValueError(f"candidates must hold point indices in [0, {n}) or the padding -1 / {n}")
    if n == 0 or cand.numel() == 0:
        return boxes.new_zeros(cand.shape)
    safe = torch.where(pad, torch.zeros_like(cand), cand)
    q = pts[safe] - boxes[:, None, :3]  # (K, P, 3)
    w = _membership(q, boxes, a)  # (K, P)
    return torch.where(pad, torch.zeros_like(w), w)


def soft_membership_gathered(gathered: torch.Tensor, pad: torch.Tensor, boxes: torch.Tensor, alpha) -> torch.Tensor:
    """:func:`soft_membership_sparse` on candidate points already gathered (a hot-loop variant).

    gathered: (K, P, 3) the candidate points of each box (any value in padded slots).
    pad: (K, P) bool, True for padded slots (they get 0). boxes: (K, 7); alpha as above.
    No input checks: callers validate once when they build ``gathered``.
    Returns (K, P); equal to ``soft_membership_sparse(points, boxes, alpha, candidates)`` with
    ``gathered = points[candidates]``.
    """
    w = _membership(gathered - boxes[:, None, :3], boxes, _as_alpha(alpha, boxes))
    return torch.where(pad, torch.zeros_like(w), w)


def box_candidates(
    points_np: np.ndarray,
    boxes_np: np.ndarray,
    *,
    margin: float,
    max_points: int | None = None,
    seed: int = 0,
    workers: int = 1,
) -> np.ndarray:
    """Indices of the points inside each box grown by ``margin`` metres, padded with -1.

    The margin should cover the sigmoid tail (a few ``1/alpha``) plus how far the boxes may move
    before the candidates are recomputed. Found with a KD-tree (see
    :func:`sfl_core.ops.boxes.box_point_pairs`); rows are sorted by point index.

    points_np: (N, 3) float, sensor frame, or a :class:`~sfl_core.ops.boxes.PointTree` over them
    (reused across calls); non-finite rows are never candidates.
    boxes_np: (K, 7) float. max_points: cap on candidates per box; a box with more keeps a
    uniform random subset of that many, drawn from ``seed`` (same inputs, same output).
    Returns (K, P) int64, P = the largest candidate count (capped), padding -1.
    """
    cloud = _as_tree(points_np)
    bx = _check_boxes("boxes_np", boxes_np)
    if max_points is not None and (not isinstance(max_points, (int, np.integer)) or max_points < 1):
        raise ValueError(f"max_points must be a positive integer or None, got {max_points!r}")
    b, p, _ = _pairs(cloud, bx, _check_margin(margin), workers)
    k = bx.shape[0]
    counts = np.bincount(b, minlength=k)
    if max_points is not None and counts.size and counts.max() > max_points:
        rng = np.random.default_rng(seed)
        keep = rng.random(b.size)
        # Rank pairs within their box by a random key and keep the lowest max_points ranks.
        order = np.lexsort((keep, b))
        b, p = b[order], p[order]
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(b.size) - starts[b]
        sel = rank < max_points
        b, p = b[sel], p[sel]
        order = np.lexsort((p, b))
        b, p = b[order], p[order]
        counts = np.bincount(b, minlength=k)
    width = int(counts.max()) if counts.size else 0
    out = np.full((k, width), -1, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    col = np.arange(b.size) - starts[b]
    out[b, col] = p
    return out
