"""Neighbour indices for the network: k nearest neighbours on a KD-tree, found without gradients.

The network never forms all-pairs distances. Every neighbourhood it uses (the kNN graph of a
cloud, the candidate matches of a point in the other cloud) is a fixed-size index set found here
with scipy's ``cKDTree`` on a detached numpy copy; the model then gathers features and positions
through those indices in torch, so gradients flow through what is gathered, never through the
choice of neighbours. Memory is O(B N k), not O(B N M).

Shapes: ``query (B, N, 3)``, ``ref (B, M, 3)`` float, metres, both clouds in the same frame.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree


def knn_indices(query: torch.Tensor | np.ndarray, ref: torch.Tensor | np.ndarray, k: int) -> torch.Tensor:
    """Indices of the ``k`` nearest points of ``ref`` for every point of ``query``, per batch item.

    query: (B, N, 3); ref: (B, M, 3) (tensors or arrays, any float dtype, finite).
    Returns (B, N, k) int64, nearest first. With ``k > M`` the list is padded with the farthest
    neighbour found, so the shape never depends on the cloud size. A point of ``query`` that is
    also in ``ref`` finds itself first (distance 0).
    """
    q = query.detach().cpu().numpy() if isinstance(query, torch.Tensor) else np.asarray(query)
    r = ref.detach().cpu().numpy() if isinstance(ref, torch.Tensor) else np.asarray(ref)
    if q.ndim != 3 or q.shape[2] != 3 or r.ndim != 3 or r.shape[2] != 3 or q.shape[0] != r.shape[0]:
        raise ValueError(f"query and ref must be (B, N, 3) and (B, M, 3), got {q.shape} and {r.shape}")
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    B, N, _ = q.shape
    M = r.shape[1]
    if M == 0:
        raise ValueError("ref has no points to be a neighbour")
    kk = min(int(k), M)
    out = np.empty((B, N, int(k)), dtype=np.int64)
    for b in range(B):
        _, idx = cKDTree(r[b].astype(np.float64)).query(q[b].astype(np.float64), k=kk)
        idx = np.asarray(idx, dtype=np.int64).reshape(N, kk)
        out[b, :, :kk] = idx
        if kk < k:
            out[b, :, kk:] = idx[:, -1:]
    return torch.from_numpy(out)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of ``x`` at ``idx``, per batch item: ``out[b, i, j] = x[b, idx[b, i, j]]``.

    x: (B, M, C); idx: (B, N, k) int64 in [0, M). Returns (B, N, k, C), differentiable in ``x``.
    """
    if x.ndim != 3 or idx.ndim != 3 or x.shape[0] != idx.shape[0]:
        raise ValueError(f"x and idx must be (B, M, C) and (B, N, k), got {tuple(x.shape)} and {tuple(idx.shape)}")
    B, M, C = x.shape
    flat = (idx + torch.arange(B, device=x.device).view(-1, 1, 1) * M).reshape(-1)
    return x.reshape(B * M, C).index_select(0, flat).reshape(idx.shape + (C,))
