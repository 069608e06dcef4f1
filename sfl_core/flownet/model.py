"""The scene flow network: :class:`SceneFlowNet`, a FLOT-style matcher with a rigid stage, and its
frozen :class:`FlowNetConfig` with the named presets in :data:`FLOWNET_PRESETS`.

Why this network. It must train in minutes on two CPU cores, so it is small (``default``: 62 k
parameters; FLOT, the paper's small model, has 0.11 M) and has no all-pairs cost volume. In a
LiDAR frame the flow of most points is the ego motion (0.5-1.5 m per frame at city speeds),
larger than the spacing of 2048 sampled points, so a candidate set of nearest target points
around a point's *own* position often misses its match, and a soft nearest-neighbour alignment
started at zero motion converges slowly or not at all. So the network first guesses the planar
ego motion without learning (a bird's-eye-view correlation, :mod:`sfl_core.flownet.coarse`),
then matches and refines from there:

    pc1, pc2 (B, N, 3), (B, M, 3)                  lidar frame (z up), metres; flow in pc2's frame
      -> kNN graphs (k_graph) of each cloud        graph.knn_indices, no gradients
      -> point features: EdgeConv layers,          shared by both clouds       (B, N, C), (B, M, C)
         concatenated and projected
      -> coarse ego guess R0, t0 (no gradients)    coarse.coarse_ego           (B, 3, 3), (B, 3)
      -> rigid stage, one iteration per rigid_sigmas_m (a soft ICP with learned matches and weights):
           candidates: the k_match target points nearest to each currently warped point
           match: feature softmax + Gaussian distance prior (matching.candidate_match) (B, N, 3)
           confidence per point: an MLP on its feature, how peaked its match is and how far
           weighted rigid fit of pc1 onto the matches (rigid.weighted_rigid_fit) -> R, t, warped
      -> local match: k_local target points nearest to each warped point, with a narrower
         learned prior; residual = match - warped                             (B, N, 3)
      -> refinement: EdgeConv layers on pc1's graph over [feature, residual, rigid flow] predict
         a gate g in (0, 1) and a correction d per point
      flow = (warped - pc1) + g * residual + d                               (B, N, 3)

The rigid fit is differentiable, so supervised and self-supervised losses both train the
confidences (which points are static) and the features that match. Moving objects get their
motion from the local match and the refinement, whose graph convolutions spread it over each
object. Neighbour indices are found on detached copies (scipy cKDTree), so memory is O(B N k)
(about 20 MB of activations per 2048-point item) and a batch of four items trains in about a
second on two idle cores.

The same weights run on any number of points, but the features see neighbourhoods of k points,
so a model should be run at the density it was trained at (:mod:`sfl_core.flownet.infer` covers
a whole scan in chunks of the training size).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from .coarse import coarse_ego
from .graph import knn_indices
from .layers import EdgeConv
from .matching import candidate_match
from .rigid import weighted_rigid_fit


@dataclass(frozen=True)
class FlowNetConfig:
    """Sizes of :class:`SceneFlowNet` (module docstring)."""

    k_graph: int = 16
    """Neighbours per point in each cloud's kNN graph (the encoder's and the refinement's)."""
    widths: tuple[int, ...] = (32, 64, 64)
    """Output widths of the encoder's EdgeConv layers, in order."""
    feature_dim: int = 64
    """Width C of the point features used for matching (the encoder's layers concatenated, projected)."""
    k_match: int = 16
    """Candidate target points per source point in each iteration of the rigid stage (nearest to
    its currently warped position)."""
    rigid_sigmas_m: tuple[float, ...] = (1.0, 0.5, 0.25)
    """Initial widths of the rigid stage's distance prior, one per iteration (learned), metres;
    their count is the number of iterations."""
    coarse: bool = True
    """Start the rigid stage from the bird's-eye-view correlation guess (:mod:`sfl_core.flownet.coarse`)
    instead of the identity."""
    coarse_cell_m: float = 0.3
    """Grid cell of that guess, metres."""
    coarse_max_shift_m: float = 3.5
    """The largest ego translation that guess searches, metres (3.5 m per 0.1 s frame: 126 km/h)."""
    k_local: int = 16
    """Candidate target points per source point in the local match (nearest to its warped position)."""
    refine_width: int = 64
    """Width of the refinement's EdgeConv layers."""
    refine_layers: int = 2
    """Number of refinement EdgeConv layers (>= 1)."""
    sigma_m: float = 0.5
    """Initial width of the local match's distance prior, metres (learned)."""
    temperature: float = 0.5
    """Initial softmax temperature of the feature similarity in both matches (learned); at 0.5 the
    untrained features weigh about as much as the distance prior, so that the first steps already
    behave like a soft ICP."""
    name: str = "custom"
    """Preset name, recorded with every run."""

    def __post_init__(self) -> None:
        if not isinstance(self.coarse, bool):
            raise ValueError(f"flownet config coarse must be True or False, got {self.coarse!r}")
        ints = {"k_graph": self.k_graph, "feature_dim": self.feature_dim, "k_match": self.k_match,
                "k_local": self.k_local, "refine_width": self.refine_width, "refine_layers": self.refine_layers}
        for key, value in ints.items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"flownet config {key} must be a positive integer, got {value!r}")
        if not self.rigid_sigmas_m or any(not isinstance(x, (int, float)) or not x > 0 for x in self.rigid_sigmas_m):
            raise ValueError(f"flownet config rigid_sigmas_m must be a non-empty tuple of positive numbers, "
                             f"got {self.rigid_sigmas_m!r}")
        if not self.widths or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in self.widths):
            raise ValueError(f"flownet config widths must be a non-empty tuple of positive integers, "
                             f"got {self.widths!r}")
        for key in ("sigma_m", "temperature", "coarse_cell_m", "coarse_max_shift_m"):
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"flownet config {key} must be a positive number, got {value!r}")

    def to_dict(self) -> dict:
        """Plain dict of every field (JSON-ready; widths as a list)."""
        d = asdict(self)
        d["widths"], d["rigid_sigmas_m"] = list(self.widths), list(self.rigid_sigmas_m)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FlowNetConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown flownet config keys: {', '.join(unknown)}")
        d = dict(d)
        for key in ("widths", "rigid_sigmas_m"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


#: Named network sizes: ``default`` (62 k parameters) and ``tiny`` (3 k, for tests).
FLOWNET_PRESETS: dict[str, FlowNetConfig] = {
    "default": FlowNetConfig(name="default"),
    "tiny": FlowNetConfig(k_graph=8, widths=(16, 16), feature_dim=16, k_match=8, rigid_sigmas_m=(0.5, 0.25), k_local=8,
                          refine_width=16, refine_layers=1, name="tiny"),
}


def resolve_flownet_config(config: "FlowNetConfig | str") -> FlowNetConfig:
    """``config`` itself or the preset it names (``ValueError`` listing them otherwise)."""
    if isinstance(config, FlowNetConfig):
        return config
    if isinstance(config, str) and config in FLOWNET_PRESETS:
        return FLOWNET_PRESETS[config]
    raise ValueError(f"unknown flownet preset {config!r}; choose from {', '.join(FLOWNET_PRESETS)}")


class FlowOutput(NamedTuple):
    """What :meth:`SceneFlowNet.forward` returns (pc2's frame, metres).

    flow: (B, N, 3) final flow of every pc1 point; rigid_flow: (B, N, 3) the rigid stage's flow
    ``R p + t - p``; R: (B, 3, 3), t: (B, 3) the rigid stage's transform (pc1 -> pc2, the ego
    motion's estimate); confidence: (B, N) in (0, 1), the weight of each point in the rigid fit.
    """

    flow: torch.Tensor
    rigid_flow: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    confidence: torch.Tensor


class FeatureEncoder(nn.Module):
    """EdgeConv layers on a cloud's kNN graph; their outputs concatenated and projected to C."""

    def __init__(self, widths: tuple[int, ...], feature_dim: int) -> None:
        super().__init__()
        layers, c_in = [], 0
        for w in widths:
            layers.append(EdgeConv(c_in, w))
            c_in = w
        self.layers = nn.ModuleList(layers)
        self.project = nn.Linear(sum(widths), feature_dim)

    def forward(self, pos: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """pos: (B, N, 3); idx: (B, N, k) the cloud's kNN graph. Returns (B, N, C)."""
        f, outs = None, []
        for layer in self.layers:
            f = layer(f, pos, idx)
            outs.append(f)
        return self.project(torch.cat(outs, dim=-1))


class SceneFlowNet(nn.Module):
    """Scene flow from pc1 to pc2 (module docstring). ``config``: a :class:`FlowNetConfig` or preset name."""

    def __init__(self, config: "FlowNetConfig | str" = "default") -> None:
        super().__init__()
        self.config = cfg = resolve_flownet_config(config)
        C = cfg.feature_dim
        self.encoder = FeatureEncoder(cfg.widths, C)
        self.log_temperature = nn.Parameter(torch.full((2,), math.log(cfg.temperature)))
        self.log_sigma = nn.Parameter(torch.tensor(math.log(cfg.sigma_m)))
        self.log_rigid_sigma = nn.Parameter(torch.tensor([math.log(x) for x in cfg.rigid_sigmas_m]))
        self.confidence = nn.Sequential(nn.Linear(C + 3, C // 2 or 1), nn.LeakyReLU(0.1), nn.Linear(C // 2 or 1, 1))
        layers, c_in = [], C + 6
        for _ in range(cfg.refine_layers):
            layers.append(EdgeConv(c_in, cfg.refine_width))
            c_in = cfg.refine_width
        self.refine = nn.ModuleList(layers)
        self.head = nn.Linear(cfg.refine_width, 4)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()

    def n_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def initial_motion(self, pc1: torch.Tensor, pc2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(R0 (B, 3, 3), t0 (B, 3))``: where the rigid stage starts, the bird's-eye-view guess of
        :func:`sfl_core.flownet.coarse.coarse_ego` per batch item (the identity with ``coarse`` off)."""
        B = pc1.shape[0]
        if not self.config.coarse:
            return torch.eye(3, dtype=pc1.dtype).expand(B, 3, 3), torch.zeros(B, 3, dtype=pc1.dtype)
        a, b = pc1.detach().cpu().numpy(), pc2.detach().cpu().numpy()
        T = np.stack([coarse_ego(a[i], b[i], cell=self.config.coarse_cell_m, max_shift=self.config.coarse_max_shift_m)
                      for i in range(B)])
        T = torch.from_numpy(T).to(dtype=pc1.dtype, device=pc1.device)
        return T[:, :3, :3], T[:, :3, 3]

    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> FlowOutput:
        """pc1: (B, N, 3), pc2: (B, M, 3) float32, finite, lidar frame, metres. Returns :class:`FlowOutput`."""
        if pc1.ndim != 3 or pc1.shape[-1] != 3 or pc2.ndim != 3 or pc2.shape[-1] != 3 or pc1.shape[0] != pc2.shape[0]:
            raise ValueError(f"pc1 and pc2 must be (B, N, 3) and (B, M, 3), got {tuple(pc1.shape)} "
                             f"and {tuple(pc2.shape)}")
        cfg = self.config
        idx1 = knn_indices(pc1, pc1, cfg.k_graph).to(pc1.device)  # (B, N, k)
        idx2 = knn_indices(pc2, pc2, cfg.k_graph).to(pc1.device)  # (B, M, k)
        f1 = self.encoder(pc1, idx1)  # (B, N, C)
        f2 = self.encoder(pc2, idx2)  # (B, M, C)
        u1, u2 = nn.functional.normalize(f1, dim=-1), nn.functional.normalize(f2, dim=-1)
        temp = self.log_temperature.exp()

        # The rigid stage: a soft ICP whose matches and weights are learned. Each iteration matches
        # the currently warped points among their k_match nearest target points, with a distance
        # prior that narrows from one iteration to the next, and refits R, t to those matches.
        R, t = self.initial_motion(pc1, pc2)  # (B, 3, 3), (B, 3), no gradients
        warped = torch.einsum("bij,bnj->bni", R, pc1) + t.unsqueeze(1)
        conf = None
        sigmas = self.log_rigid_sigma.exp()
        for it in range(len(cfg.rigid_sigmas_m)):
            cand = knn_indices(warped, pc2, cfg.k_match).to(pc1.device)  # (B, N, K)
            match, prob = candidate_match(u1, u2, pc2, cand, temp[0], query=warped, sigma=sigmas[it])  # (B, N, 3)
            peak = prob.max(dim=-1).values  # (B, N)
            entropy = -(prob * prob.clamp_min(1e-12).log()).sum(-1) / math.log(prob.shape[-1] + 1)  # (B, N)
            dist = (match - warped).norm(dim=-1, keepdim=True) / sigmas[it]  # (B, N, 1)
            conf = torch.sigmoid(self.confidence(torch.cat([f1, peak.unsqueeze(-1), entropy.unsqueeze(-1), dist], -1)))
            conf = conf.squeeze(-1)  # (B, N)
            R, t = weighted_rigid_fit(pc1, match, conf)
            warped = torch.einsum("bij,bnj->bni", R, pc1) + t.unsqueeze(1)  # (B, N, 3)
        rigid_flow = warped - pc1

        cand2 = knn_indices(warped, pc2, cfg.k_local).to(pc1.device)  # (B, N, k_local)
        local, _ = candidate_match(u1, u2, pc2, cand2, temp[1], query=warped, sigma=self.log_sigma.exp())
        residual = local - warped  # (B, N, 3)

        h = torch.cat([f1, residual, rigid_flow], dim=-1)
        for layer in self.refine:
            h = layer(h, pc1, idx1)
        out = self.head(h)  # (B, N, 4)
        gate = torch.sigmoid(out[..., 3:])
        flow = rigid_flow + gate * residual + out[..., :3]
        return FlowOutput(flow=flow, rigid_flow=rigid_flow, R=R, t=t, confidence=conf)
