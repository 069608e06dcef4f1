"""A trained network on a whole scan pair: a flow for every row of the source file.

The network sees ``n`` points per cloud, as in training. :func:`predict_flow` draws ``n`` target
rows once, splits the source's region (finite, |x|, |y| < 35 m, not ground) into chunks of ``n``
rows in random order (the last chunk topped up with other region rows) and runs every chunk
against that one target sample, so each region row gets its own prediction at the density the
network was trained at. Rows outside the region (ground, beyond the crop, or not asked for) get
the flow of the network's rigid stage, the ego motion's estimate (the chordal mean of the chunks'
rotations and the mean of their translations); non-finite rows get NaN.

Frames: lidar (z up); the flow is in pc2's frame, ego motion included, as every sfl flow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .data import draw_rows, scan_region
from .model import SceneFlowNet


@dataclass(frozen=True, eq=False)
class Prediction:
    """flow: (N, 3) float32, row-aligned with the source (NaN for non-finite rows); ego_T: (4, 4)
    float64, the rigid stage's pc1 -> pc2 transform; predicted: (N,) bool, rows the network
    predicted (the others carry ``ego_T``'s flow); seconds: wall time of the forward passes."""

    flow: np.ndarray
    ego_T: np.ndarray
    predicted: np.ndarray
    seconds: float


def chordal_mean(R: np.ndarray) -> np.ndarray:
    """The rotation closest (Frobenius) to the mean of rotations ``R (K, 3, 3)``."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


@torch.no_grad()
def predict_flow(model: SceneFlowNet, pc1: np.ndarray, pc2: np.ndarray, *, n_points: int,
                 ground1: np.ndarray | None = None, ground2: np.ndarray | None = None,
                 rows: np.ndarray | None = None, seed: int = 0, batch_size: int = 4,
                 name: str = "pair") -> Prediction:
    """Run ``model`` over the pair (module docstring).

    pc1: (N, 3), pc2: (M, 3) float, lidar frame (non-finite rows allowed). n_points: points per
    cloud per forward pass (the training size). ground1, ground2: (N,), (M,) bool ground masks of
    the network's input region, None to fit them (:func:`~sfl_core.flownet.data.scan_region`).
    rows: (N,) bool, predict only these rows of the region (None: all of it). seed: the row
    sampling. Raises ``ValueError`` naming ``name`` when a scan has no usable row.
    """
    import time

    pc1 = np.asarray(pc1, dtype=np.float32)
    pc2 = np.asarray(pc2, dtype=np.float32)
    region1, region2 = scan_region(pc1, ground1), scan_region(pc2, ground2)
    if rows is not None:
        region1 = region1 & np.asarray(rows, dtype=bool)
    if not region1.any() or not region2.any():
        which = "source" if not region1.any() else "target"
        raise ValueError(f"{name}: the {which} scan has no non-ground point within 35 m to predict from")
    rng = np.random.default_rng(seed)
    target = torch.from_numpy(pc2[draw_rows(region2, n_points, rng)])  # (n, 3)
    todo = rng.permutation(np.flatnonzero(region1))
    n_chunks = -(-len(todo) // n_points)
    pad = n_chunks * n_points - len(todo)
    extra = rng.choice(np.flatnonzero(region1), size=pad, replace=pad > region1.sum())
    chunks = np.concatenate([todo, extra]).reshape(n_chunks, n_points)
    flow = np.full(pc1.shape, np.nan, dtype=np.float32)
    Rs, ts = [], []
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    try:
        for start in range(0, n_chunks, batch_size):
            batch = chunks[start:start + batch_size]  # (b, n)
            src = torch.from_numpy(pc1[batch])  # (b, n, 3)
            out = model(src, target.unsqueeze(0).expand(len(batch), -1, -1).contiguous())
            f = out.flow.numpy()
            for j, idx in enumerate(batch):
                keep = idx if start + j < n_chunks - 1 or pad == 0 else idx[: n_points - pad]
                flow[keep] = f[j, : len(keep)]
            Rs.append(out.R.double().numpy())
            ts.append(out.t.double().numpy())
    finally:
        model.train(was_training)
    seconds = time.perf_counter() - t0
    ego_T = np.eye(4)
    ego_T[:3, :3] = chordal_mean(np.concatenate(Rs))
    ego_T[:3, 3] = np.concatenate(ts).mean(axis=0)
    predicted = np.zeros(len(pc1), dtype=bool)
    predicted[todo] = True
    finite = np.isfinite(pc1).all(axis=1)
    rest = finite & ~predicted
    p = pc1[rest].astype(np.float64)
    flow[rest] = (p @ ego_T[:3, :3].T + ego_T[:3, 3] - p).astype(np.float32)
    return Prediction(flow=flow, ego_T=ego_T, predicted=predicted, seconds=seconds)
