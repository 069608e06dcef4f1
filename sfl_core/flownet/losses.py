"""Training losses: supervised (end-point error to the label flow) and self-supervised (Chamfer +
smoothness, no labels), each with a term on the network's rigid stage.

Shapes: ``pc1, flow, gt (B, N, 3)``, ``pc2 (B, M, 3)``, metres, flow in pc2's frame. Nearest
neighbours are found without gradients (:func:`sfl_core.flownet.graph.knn_indices`) and the
distances recomputed in torch, as :mod:`sfl_core.ops.knn` does for the labeller.
"""

from __future__ import annotations

import torch

from .graph import gather, knn_indices
from .model import FlowOutput

LOSS_KINDS: tuple[str, ...] = ("epe", "l1")
"""``epe``: mean Euclidean end-point error (the metric itself, an L2 norm per point); ``l1``: mean
absolute error per coordinate (the L1 norm per point, as FLOT trains)."""


def endpoint_loss(pred: torch.Tensor, gt: torch.Tensor, kind: str = "epe", *,
                  truncate_m: float | None = None) -> torch.Tensor:
    """Mean per-point error of ``pred`` against ``gt`` (both (B, N, 3)); ``kind`` in
    :data:`LOSS_KINDS`. truncate_m: cap each point's error (its gradient is zero beyond), so that
    points the prediction is not meant to explain (movers, for the rigid stage) do not pull."""
    diff = pred - gt
    if kind == "epe":
        err = torch.sqrt((diff * diff).sum(-1) + 1e-12)  # (B, N)
    elif kind == "l1":
        err = diff.abs().sum(-1)
    else:
        raise ValueError(f"loss must be one of {', '.join(LOSS_KINDS)}, got {kind!r}")
    if truncate_m is not None:
        err = err.clamp(max=truncate_m)
    return err.mean()


def chamfer_loss(warped: torch.Tensor, pc2: torch.Tensor, *, truncate_m: float = 2.0) -> torch.Tensor:
    """Two-sided Chamfer distance between the warped source (B, N, 3) and the target (B, M, 3):
    the mean distance of each point to the nearest point of the other cloud, each capped at
    ``truncate_m`` (a point with no counterpart, e.g. newly seen, stops pulling)."""
    fwd = knn_indices(warped, pc2, 1).to(warped.device)  # (B, N, 1)
    bwd = knn_indices(pc2, warped, 1).to(warped.device)  # (B, M, 1)
    d_fwd = (gather(pc2, fwd).squeeze(2) - warped).norm(dim=-1)  # (B, N)
    d_bwd = (gather(warped, bwd).squeeze(2) - pc2).norm(dim=-1)  # (B, M)
    return d_fwd.clamp(max=truncate_m).mean() + d_bwd.clamp(max=truncate_m).mean()


def smoothness_loss(pc1: torch.Tensor, flow: torch.Tensor, k: int = 8) -> torch.Tensor:
    """Mean distance between each point's flow and the flows of its ``k`` nearest source
    neighbours (rigid objects move as one; the self-supervised prior)."""
    idx = knn_indices(pc1, pc1, k + 1)[:, :, 1:].to(pc1.device)  # (B, N, k), self excluded
    return (gather(flow, idx) - flow.unsqueeze(2)).norm(dim=-1).mean()


def supervised_loss(out: FlowOutput, gt: torch.Tensor, *, kind: str = "epe", rigid_weight: float = 0.5,
                    rigid_truncate_m: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """``(loss, parts)``: the end-point loss of the final flow plus ``rigid_weight`` times the
    truncated end-point loss of the rigid stage's flow (the ego motion explains the static points;
    truncation keeps movers from dragging it)."""
    final = endpoint_loss(out.flow, gt, kind)
    rigid = endpoint_loss(out.rigid_flow, gt, kind, truncate_m=rigid_truncate_m)
    loss = final + rigid_weight * rigid
    return loss, {"final": float(final.detach()), "rigid": float(rigid.detach())}


def self_supervised_loss(out: FlowOutput, pc1: torch.Tensor, pc2: torch.Tensor, *, smooth_weight: float = 1.0,
                         smooth_k: int = 8, rigid_weight: float = 0.5, truncate_m: float = 2.0,
                         rigid_truncate_m: float = 0.5) -> tuple[torch.Tensor, dict[str, float]]:
    """``(loss, parts)`` without labels: Chamfer of pc1 + flow to pc2, plus ``smooth_weight`` x
    smoothness, plus ``rigid_weight`` x the Chamfer of the rigidly warped pc1 (capped tighter at
    ``rigid_truncate_m``, so that only points the ego motion explains pull on it)."""
    chamfer = chamfer_loss(pc1 + out.flow, pc2, truncate_m=truncate_m)
    smooth = smoothness_loss(pc1, out.flow, smooth_k)
    rigid = chamfer_loss(pc1 + out.rigid_flow, pc2, truncate_m=rigid_truncate_m)
    loss = chamfer + smooth_weight * smooth + rigid_weight * rigid
    return loss, {"chamfer": float(chamfer.detach()), "smooth": float(smooth.detach()), "rigid": float(rigid.detach())}
