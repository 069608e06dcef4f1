"""Nearest neighbours on a KD-tree, and a differentiable distance recomputed from their indices.

The search itself is not differentiable and does not need to be: :class:`NNIndex` finds the
neighbour indices in numpy (scipy ``cKDTree``), and :func:`gathered_sq_distance` recomputes the
squared distance to those neighbours in torch, so gradients flow to the query points (and the
target) but not through the choice of neighbour. This is how Chamfer-style losses are usually
differentiated, and it keeps the expensive search out of autograd.

Points are ``(N,D)`` with ``D = 3`` (xyz, metres) or ``D = 6`` (xyz and a weighted normal,
``[x, y, z, w*nx, w*ny, w*nz]``); query and target must be in the same frame and layout.

"No neighbour" (only with a finite ``distance_upper_bound``) is reported as index ``N`` (the
number of target points) and distance ``inf``, scipy's convention: ``N`` fails loudly if used to
index the target, where ``-1`` would silently pick the last point. Test with ``idx < index.n``.

torch is imported inside the torch helpers only, so ``import sfl_core.ops`` stays numpy-only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

__all__ = ["NNIndex", "nearest", "gathered_sq_distance", "nearest_sq_distance"]


def _check_cloud(name: str, x, dim: int | None = None) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 2 or arr.shape[1] not in (3, 6) or (dim is not None and arr.shape[1] != dim):
        want = f"(N, {dim})" if dim is not None else "(N, 3) or (N, 6)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name} must be a float array, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=1)))
        raise ValueError(f"{name} has {bad} rows with non-finite coordinates; pass finite rows only")
    return arr


class NNIndex:
    """A KD-tree over a fixed target cloud, queried many times.

    target: (N, D) float, D = 3 or 6, finite (N may be 0: every query then finds no neighbour).
    leafsize: cKDTree leaf size.
    """

    def __init__(self, target: np.ndarray, *, leafsize: int = 16) -> None:
        self.target = _check_cloud("target", target)
        #: Number of target points; also the index reported for "no neighbour".
        self.n = int(self.target.shape[0])
        #: Columns per point (3 or 6).
        self.dim = int(self.target.shape[1])
        #: The underlying scipy tree (built over float64 copies of ``target``).
        from scipy.spatial import cKDTree  # imported here: scipy.spatial takes 0.25 s to import

        self.tree = cKDTree(self.target, leafsize=leafsize)

    def __repr__(self) -> str:
        return f"NNIndex(n={self.n}, dim={self.dim})"

    def query(
        self,
        src: np.ndarray,
        k: int = 1,
        distance_upper_bound: float = np.inf,
        workers: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Find the ``k`` nearest target points of each query point.

        src: (M, D) float, same layout as the target. k: neighbours per point (>= 1).
        distance_upper_bound: neighbours farther than this (Euclidean, in D dims) are not returned.
        workers: threads for scipy (-1 = all cores).
        Returns ``dist`` float64 and ``idx`` int64, shaped (M,) for ``k == 1`` and (M, k) otherwise,
        sorted by distance; a missing neighbour has ``idx == self.n`` and ``dist == inf``.
        """
        src = _check_cloud("src", src, self.dim)
        if not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        if not distance_upper_bound > 0:
            raise ValueError(f"distance_upper_bound must be positive, got {distance_upper_bound!r}")
        m = src.shape[0]
        shape = (m,) if k == 1 else (m, int(k))
        if m == 0 or self.n == 0:
            return np.full(shape, np.inf), np.full(shape, self.n, dtype=np.int64)
        dist, idx = self.tree.query(
            src, k=int(k), distance_upper_bound=distance_upper_bound, workers=workers
        )
        return np.asarray(dist, dtype=np.float64).reshape(shape), np.asarray(idx, dtype=np.int64).reshape(shape)


def nearest(src: np.ndarray, target_or_index: np.ndarray | NNIndex, *, workers: int = 1) -> np.ndarray:
    """Index of the nearest target point of every query point.

    src: (M, D) float; target_or_index: a (N, D) float target cloud (a tree is built for this one
    call) or an :class:`NNIndex` to reuse. Returns idx (M,) int64 in [0, N) (N when the target is
    empty).
    """
    index = target_or_index if isinstance(target_or_index, NNIndex) else NNIndex(target_or_index)
    return index.query(src, k=1, workers=workers)[1]


def gathered_sq_distance(src: "torch.Tensor", target: "torch.Tensor", idx: "torch.Tensor") -> "torch.Tensor":
    """Squared distance from each query point to a chosen target point, differentiably.

    ``out[i] = |src[i] - target[idx[i]]|^2``. Gradients flow to ``src`` and ``target``; ``idx``
    is treated as a constant (the neighbour choice is not differentiated).

    src: (M, D) float tensor (typically requires_grad). target: (N, D) tensor, same dtype and
    device. idx: (M,) integer tensor with values in [0, N) (filter "no neighbour" entries, which
    are N, before calling). Returns (M,) tensor.
    """
    import torch

    if src.ndim != 2 or target.ndim != 2 or src.shape[1] != target.shape[1]:
        raise ValueError(
            f"src and target must be (M, D) and (N, D) with the same D, got {tuple(src.shape)} "
            f"and {tuple(target.shape)}"
        )
    if idx.shape != (src.shape[0],):
        raise ValueError(f"idx must have shape ({src.shape[0]},), got {tuple(idx.shape)}")
    if idx.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"idx must be an integer tensor, got {idx.dtype}")
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= target.shape[0]):
        raise ValueError(
            f"idx values must lie in [0, {target.shape[0]}); drop 'no neighbour' entries first"
        )
    diff = src - target[idx.long()]  # (M, D)
    return (diff * diff).sum(dim=-1)


def nearest_sq_distance(
    src: "torch.Tensor",
    index: NNIndex,
    target: "torch.Tensor | None" = None,
    *,
    workers: int = 1,
) -> tuple["torch.Tensor", "torch.Tensor"]:
    """Squared distance from each query point to its nearest target point, differentiable in ``src``.

    Searches ``index`` with a detached copy of ``src``, then calls :func:`gathered_sq_distance`.
    src: (M, D) float tensor. index: an :class:`NNIndex` over the target (N >= 1).
    target: the same target as a (N, D) tensor (built from ``index.target`` in ``src``'s dtype
    and device when omitted; pass it to avoid the copy in a loop). Returns ``(sq_dist (M,),
    idx (M,) int64)``.
    """
    import torch

    if index.n == 0:
        raise ValueError("index has no target points, so there is no nearest neighbour")
    if target is None:
        target = torch.as_tensor(index.target, dtype=src.dtype, device=src.device)
    _, idx_np = index.query(src.detach().cpu().numpy(), k=1, workers=workers)
    idx = torch.from_numpy(idx_np).to(src.device)
    return gathered_sq_distance(src, target, idx), idx
