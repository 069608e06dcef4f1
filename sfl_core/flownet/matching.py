"""Soft correspondence over candidate sets: where in the target cloud each source point goes.

Each source point i has a fixed set of K candidate target points ``cand[i]`` (its K nearest
target points, found without gradients by :func:`sfl_core.flownet.graph.knn_indices`). Its match
is the softmax-weighted mean of the candidates' positions, the weights coming from the cosine
similarity of the two points' features (sharpened by a learned temperature) and, optionally, a
Gaussian prior on the distance from a predicted position (learned width):

    s_ij = <u_i, v_j> / tau  -  |q_j - x_i|^2 / (2 sigma^2)            (B, N, K)
    match_i = sum_j softmax_j(s_ij) q_j                                 (B, N, 3)

This is the transport plan of FLOT restricted to K candidates per point, without the Sinkhorn
normalisation over the target (one softmax per source point): memory O(B N K C) instead of
O(B N M). With K = 32 and C = 64 at 2048 points a batch item costs about 17 MB of activations.
"""

from __future__ import annotations

import torch

from .graph import gather


def candidate_match(u1: torch.Tensor, u2: torch.Tensor, pos2: torch.Tensor, cand: torch.Tensor,
                    temperature: torch.Tensor, *, query: torch.Tensor | None = None,
                    sigma: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(match (B, N, 3), prob (B, N, K))``: the soft match of every source point (module docstring).

    u1: (B, N, C) unit source features; u2: (B, M, C) unit target features; pos2: (B, M, 3) target
    positions (metres); cand: (B, N, K) int64 candidate target indices; temperature: scalar tensor
    > 0; query: (B, N, 3) predicted positions of the source points and sigma (scalar tensor > 0,
    metres) for the distance prior, both or neither.
    """
    if (query is None) != (sigma is None):
        raise ValueError("candidate_match needs both query and sigma for the distance prior, or neither")
    q = gather(pos2, cand)  # (B, N, K, 3)
    score = (u1.unsqueeze(2) * gather(u2, cand)).sum(-1) / temperature  # (B, N, K)
    if query is not None:
        score = score - ((q - query.unsqueeze(2)) ** 2).sum(-1) / (2.0 * sigma * sigma)
    prob = torch.softmax(score, dim=-1)
    return (prob.unsqueeze(-1) * q).sum(dim=2), prob
