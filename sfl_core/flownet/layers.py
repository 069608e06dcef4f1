"""The network's one building block: a graph convolution over a fixed kNN graph (EdgeConv-style).

For point i with neighbours j (indices from :func:`sfl_core.flownet.graph.knn_indices`), an
EdgeConv whose first layer is linear,

    h_i = max_j act(A f_i + B f_j + P (p_j - p_i) + b),

equals ``act(A f_i - P p_i + b + max_j (B f_j + P p_j))`` because ``act`` (leaky ReLU) is
increasing and the ``i`` terms do not depend on ``j``. So each layer computes one projection per
point, ``g_j = B f_j + P p_j``, takes its channel-wise maximum over each neighbourhood (a gather
of (B, N, k, C) and a max: no per-edge arithmetic), adds the centre's own term and applies a
second linear map:

    out_i = act(norm(W act(A f_i - P p_i + b + max_j g_j)))      (B, N, C)   (+ f_i when widths agree)

The max of a linear function of the neighbours' positions is the neighbourhood's extent along
each learned direction (its support function), so the layer sees local shape while staying
translation invariant. ``p`` are positions in metres, ``f`` point features (None for the first
layer, which sees geometry only).
"""

from __future__ import annotations

import torch
from torch import nn

from .graph import gather


class EdgeConv(nn.Module):
    """One graph convolution (module docstring). c_in: input feature width (0: no features);
    c_out: output width."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        if c_in < 0 or c_out < 1:
            raise ValueError(f"EdgeConv widths must be c_in >= 0 and c_out >= 1, got {c_in}, {c_out}")
        self.c_in, self.c_out = c_in, c_out
        self.offset = nn.Linear(3, c_out)
        self.centre = nn.Linear(c_in, c_out, bias=False) if c_in else None
        self.neighbour = nn.Linear(c_in, c_out, bias=False) if c_in else None
        self.out = nn.Linear(c_out, c_out)
        self.norm = nn.LayerNorm(c_out)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, f: torch.Tensor | None, pos: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """f: (B, N, c_in) or None; pos: (B, N, 3) metres; idx: (B, N, k) neighbours of each point
        in the same cloud. Returns (B, N, c_out)."""
        Pp = self.offset(pos)  # (B, N, C), includes the bias b
        g = Pp - self.offset.bias
        centre = 2 * self.offset.bias - Pp  # b - P p_i
        if self.c_in:
            if f is None or f.shape[-1] != self.c_in:
                raise ValueError(f"EdgeConv expects features of width {self.c_in}")
            g = g + self.neighbour(f)
            centre = centre + self.centre(f)
        h = self.act(centre + gather(g, idx).max(dim=2).values)  # (B, N, C)
        h = self.act(self.norm(self.out(h)))
        return h + f if self.c_in == self.c_out else h
