"""Joint optimisation of boxes, ego motion, per-box rigid motions and motion probabilities.

Paper section 3.2 (RSF-style). Parameters, all in the source frame unless stated:

- ego motion: a rotation vector (composed on the initial rotation) and a translation, so
  ``p_tgt = R_e p + t_e`` is always a proper rigid transform (no SVD projection needed);
- per box k: centre offset (3), log-size (3) and heading offset from its anchor; a rigid motion
  about its ego-moved centre: yaw ``theta_k`` and an x-y translation ``t_k`` (target frame); a
  motion-probability logit, ``P_k = sigmoid(logit_k)``.

Soft membership ``w_k(p)`` of source point p in box k is the product over the box axes of
``sigmoid(alpha (q + s/2)) - sigmoid(alpha (q - s/2))`` (the "step-like boxes made
differentiable"), evaluated only on each box's candidate points (a KD-tree query refreshed on a
schedule), never on a dense box x point grid.

Loss per point, a mixture of the two explanations of where it went (equations 2-3):

    static share  s(p) = clamp(1 - sum_k w_k(p) P_k, 0, 1)
    L_bg = sum_p s(p) rho(d_bg(p)) / n          d_bg: NN distance of the ego-warped point
    L_fg = sum_k sum_p w_k(p) P_k (rho(d_k(p)) + eps) / n
                                                d_k: NN distance of the box-warped point

Every point enters L_bg (weighted by how static it is), so points outside every box constrain the
ego motion too (the official code only used points inside boxes). ``d`` uses the target's normals
(the paper's ``N_T (+) PC_T``): the neighbour is found in xyz by the KD-tree (a 6-D search was 4x
slower), and the distance is mostly point-to-plane along the target normal, plus a small
point-to-point part and the normal difference. Plain point-to-point distances reward boxes that
slide along walls: the ring pattern of a LiDAR moves with the sensor, so a wall's points match
better shifted than in place, an artefact that point-to-plane distances do not have. ``rho`` is
a distance truncated at ``tau``: points with no true correspondence cost a constant and cannot
pull. ``eps`` is the price of declaring motion. Regularisers: heading (a moving box's heading
follows its motion), yaw (small per-box rotations), mass (moving boxes want points), dimensions
(log-sizes near the anchor's). Optional reverse term (the paper's delta, read as the
target-to-warped half of a two-sided Chamfer distance): each target point's NN distance to the
source warped by its currently most likely motion.

Points a box's motion hides from the target's sensor (``hidden_cost``): a surface the motion
turns away from the sensor, or edge-on to it, or moves below the lowest elevation the target's
lidar saw in that direction (the field of view's edge, the ego vehicle's own shadow), cannot be
in the target however right the motion is. A car overtaken by the ego shows its rear face in the
source and only its side in the target; charged the full distance, those rows argue for zero
motion. They cost ``min(d_bg, hidden_cost)`` instead (the motion explains their absence, but a
point the ego motion fits well gains nothing from being hidden) and do not pull the motion.

Correspondences are indices found without gradient and refreshed every ``nn_every`` iterations;
distances to them are recomputed in torch with gradient (ICP-like alternation inside Adam).

Adaptive alpha (the membership slope), switchable by ``alpha_rule``:
- ``fixed``: alpha stays ``alpha``;
- ``anneal``: alpha grows geometrically from ``alpha_start`` to ``alpha`` (soft boxes first, which
  reach farther points, then sharp ones);
- ``paper``: alpha follows the variance of the background NN residuals relative to its first
  value (lower variance, so fewer movers, gives a smaller alpha and so lower memberships), as the
  paper describes;
- ``official``: the released code's direction (alpha rises slowly while the variance is small,
  drops when it is large).

One iteration of :func:`optimize_motion`: learning rates and alpha (``_schedule``); the ego warp
of the sample and the current boxes; each box's candidates when they are due
(``_refresh_candidates``); their memberships and ego and box warps (``_move_candidates``); on a
refresh (every ``nn_every`` iterations and with new candidates) new correspondences, the
Gauss-Newton motion step and the reverse term's hard warp (``_refresh_matches``); the loss
(``_losses``) and an Adam step; the variance rules of alpha (``_update_alpha``); the early stop
(``_should_stop``). Those steps create their tensors in one fixed order: autograd sums the
gradients that meet at a tensor in an order set by it, so moving a line changes the last bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np
import torch

from ..ops.adam import Adam
from ..ops.boxes import PointTree
from ..ops.knn import NNIndex
from ..ops.membership import box_candidates, soft_membership_gathered
from ..ops.so3 import so3_exp_torch, yaw_rotation_torch
from .config import OptimizeConfig


@dataclass
class OptimizeResult:
    """Raw optimiser output (numpy, float64 transforms)."""

    ego_T: np.ndarray
    boxes: np.ndarray
    motion: np.ndarray
    motion_prob: np.ndarray
    loss_history: np.ndarray
    terms: dict[str, float]
    iterations: int
    alpha: float


def _robust(sq: "torch.Tensor", tau: float) -> "torch.Tensor":
    """Distance from a squared distance, smooth at 0 and capped at tau (no gradient beyond)."""
    return torch.clamp(torch.sqrt(sq + 1e-6), max=tau)


def _hidden(pts, normals, sensor, fov, config, was):
    """Which moved points (..., 3) the target's sensor cannot see, (...) bool: their normals face
    away from it or edge-on (cosine below ``config.hidden_cos``), or they lie outside its
    vertical field of view ``fov`` = (lowest per azimuth sector (B,) tensor, highest) elevation
    in radians, when given; ``was`` (...) is each point's cosine in the source, which the motion
    must lower by ``config.hidden_drop`` (see ``distance.hidden_from_sensor``)."""
    cos = _facing(pts, normals, sensor)
    out = (cos < config.hidden_cos) & (cos < was - config.hidden_drop)
    if fov is not None:
        lo, hi = fov
        ray = sensor - pts
        el = torch.atan2(-ray[..., 2], torch.sqrt(ray[..., 0] ** 2 + ray[..., 1] ** 2 + 1e-9))
        B = len(lo)
        az = torch.floor((torch.atan2(-ray[..., 1], -ray[..., 0]) + np.pi) / (2 * np.pi) * B).long() % B
        out = out | (el < lo[az]) | (el > hi)
    return out


def _facing(pts, normals, sensor):
    """Cosine between each normal (..., 3) and the direction from its point to ``sensor`` (3,)."""
    ray = sensor - pts
    return (normals * ray).sum(-1) / torch.sqrt((ray * ray).sum(-1) + 1e-9)


def _pair_sq(a, b, na, nb, wn2, mix, slack):
    """Squared distance between matched rows (..., 3).

    Point-to-plane along the target normal ``nb``; the tangential offset to the neighbour counts
    only beyond ``slack`` (m), so sliding along a surface is free but landing next to it is not;
    plus ``mix`` times the full point-to-point distance and ``wn2`` times the normal difference.
    """
    diff = a - b
    along = (diff * nb).sum(-1)
    full = (diff * diff).sum(-1)
    tangential = torch.sqrt(torch.clamp(full - along * along, min=0.0) + 1e-9)
    beyond = torch.clamp(tangential - slack, min=0.0)
    return along * along + beyond * beyond + mix * full + wn2 * ((na - nb) ** 2).sum(-1)


def _gauss_newton_motion(y, q, nq, centre, weight, *, damping: float, trunc: float, slack: float):
    """One damped Gauss-Newton step on every box's motion (yaw, tx, ty), ``(K, 3)``.

    Minimises the weighted point-to-plane residuals ``nq . (y - q)`` of each box's warped
    candidate points ``y (K,P,3)`` against their matched target points ``q`` and normals ``nq``,
    linearised in a yaw about the box's current centre ``centre (K,3)`` and an x-y shift.
    ``weight (K,P)`` is the soft membership; pairs with a residual above ``trunc`` or a
    tangential offset beyond ``slack + trunc`` get no weight (they are not correspondences).
    Levenberg-Marquardt damping keeps directions the points cannot see (sliding along a face)
    from moving: their step is near zero rather than noise.
    """
    diff = y - q  # (K, P, 3)
    r = (nq * diff).sum(-1)  # (K, P)
    tang = torch.sqrt(torch.clamp((diff * diff).sum(-1) - r * r, min=0.0))
    wgt = weight * ((r.abs() < trunc) & (tang < slack + trunc))
    d = y - centre[:, None]  # (K, P, 3)
    a = torch.stack([nq[..., 1] * d[..., 0] - nq[..., 0] * d[..., 1], nq[..., 0], nq[..., 1]], dim=-1)  # (K, P, 3)
    H = torch.einsum("kp,kpi,kpj->kij", wgt, a, a)  # (K, 3, 3)
    g = torch.einsum("kp,kpi,kp->ki", wgt, a, r)  # (K, 3)
    mass = wgt.sum(-1)  # (K,)
    diag = torch.diagonal(H, dim1=-2, dim2=-1)
    Hd = H + torch.diag_embed(damping * diag + 1e-3 * mass[:, None] + 1e-6)
    step = -torch.linalg.solve(Hd, g[..., None])[..., 0]  # (K, 3)
    step = step * (mass > 5.0)[:, None]
    step[:, 0] = step[:, 0].clamp(-0.05, 0.05)
    step[:, 1:] = step[:, 1:].clamp(-0.5, 0.5)
    return step


@dataclass(frozen=True, eq=False)
class _Problem:
    """What stays fixed while one pair is optimised (float32 tensors; n source, m target rows)."""

    config: OptimizeConfig
    S: torch.Tensor
    """(n,3) source sample, source frame."""
    NS: torch.Tensor
    """(n,3) its unit normals."""
    T: torch.Tensor
    """(m+1,3) target points, target frame, and a far sentinel row (see ``optimize_motion``)."""
    NT: torch.Tensor
    """(m+1,3) their normals (+z for the sentinel)."""
    R0: torch.Tensor
    """(3,3) initial ego rotation."""
    t0: torch.Tensor
    """(3,) initial ego translation."""
    A: torch.Tensor
    """(K,7) anchor boxes, source frame."""
    O: torch.Tensor
    """(3,) the sensor's position."""
    fov: tuple[torch.Tensor, float] | None
    """The target lidar's elevation limits (lowest per azimuth sector (B,), highest), or None."""
    index: NNIndex
    """KD-tree over the target points."""
    src_tree: PointTree
    """KD-tree over the source sample (the candidate queries)."""
    rev_tgt: torch.Tensor | None
    """(r,3) target subsample of the reverse term; None when the term is off."""

    @property
    def n(self) -> int:
        return len(self.S)

    @property
    def K(self) -> int:
        return len(self.A)


@dataclass(frozen=True, eq=False)
class _Params:
    """The optimised leaves, float32 with gradient (see the module docstring)."""

    w_e: torch.Tensor
    """(3,) ego rotation vector, composed on the initial rotation."""
    t_e: torch.Tensor
    """(3,) ego translation on top of the initial one."""
    off: torch.Tensor
    """(K,3) box centre offsets from the anchors."""
    logsize: torch.Tensor
    """(K,3) log-size offsets from the anchors."""
    dyaw: torch.Tensor
    """(K,) heading offsets from the anchors."""
    theta: torch.Tensor
    """(K,) box yaw motions about their ego-moved centres."""
    tk: torch.Tensor
    """(K,2) box x-y motions, target frame."""
    logit: torch.Tensor
    """(K,) motion-probability logits."""

    def ego(self, prob: _Problem) -> tuple[torch.Tensor, torch.Tensor]:
        """The ego rotation (3,3) and translation (3,), source -> target."""
        Re = so3_exp_torch(self.w_e) @ prob.R0
        return Re, prob.t0 + self.t_e

    def boxes(self, prob: _Problem) -> torch.Tensor:
        """The current boxes (K,7), source frame."""
        A = prob.A
        return torch.cat([A[:, :3] + self.off, A[:, 3:6] * torch.exp(self.logsize), (A[:, 6] + self.dyaw)[:, None]],
                         dim=1)

    def box_motion(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each box's yaw rotation (K,3,3) and shift (K,3) (x-y motion, no z)."""
        Rz = yaw_rotation_torch(self.theta)
        shift = torch.cat([self.tk, torch.zeros(len(self.tk), 1, dtype=torch.float32)], dim=1)
        return Rz, shift

    def motion(self) -> torch.Tensor:
        """[yaw, tx, ty] per box, (K,3)."""
        return torch.cat([self.theta[:, None], self.tk], dim=1)


@dataclass(eq=False)
class _Matches:
    """Each box's candidate source rows and every row's matched target row: found without
    gradient, fixed between refreshes (P candidates per box, -1 padded)."""

    cand: torch.Tensor
    """(K,P) long candidate rows of the source sample, -1 = none."""
    valid: torch.Tensor
    """(K,P) bool, ``cand >= 0``."""
    safe: torch.Tensor
    """(K,P) long, ``cand`` with -1 replaced by row 0 (for gathers)."""
    idx_bg: torch.Tensor
    """(n,) long matched target row of each ego-warped source row (m = none: the sentinel)."""
    idx_fg: torch.Tensor
    """(K,P) long matched target row of each box-warped candidate."""
    S_cand: torch.Tensor | None = None
    """(K,P,3) the candidates' source points."""
    NS_cand: torch.Tensor | None = None
    """(K,P,3) their normals."""
    cos_cand: torch.Tensor | None = None
    """(K,P) how they face the sensor in the source."""
    T_bg: torch.Tensor | None = None
    """(n,3) ``T[idx_bg]``, the matched target points of the source rows."""
    NT_bg: torch.Tensor | None = None
    """(n,3) their normals."""
    T_fg: torch.Tensor | None = None
    """(K,P,3) ``T[idx_fg]``, the matched target points of the candidates."""
    NT_fg: torch.Tensor | None = None
    """(K,P,3) their normals."""
    rev_idx: torch.Tensor | None = None
    """(r,) long nearest hard-warped source row of each reverse-term target point."""
    rev_box: torch.Tensor | None = None
    """(H,) long box of each row that the hard warp moves by a box's motion ..."""
    rev_slot: torch.Tensor | None = None
    """(H,) long ... its candidate slot in that box ..."""
    rev_pts: torch.Tensor | None = None
    """(H,) long ... and its row of the source sample."""


@dataclass(frozen=True, eq=False)
class _Moved:
    """This iteration's box-warped candidates, with gradient."""

    w: torch.Tensor
    """(K,P) soft membership of each candidate in its box."""
    ce: torch.Tensor
    """(K,3) ego-moved box centres, target frame."""
    shift: torch.Tensor
    """(K,3) the boxes' x-y motion."""
    Sc: torch.Tensor
    """(K,P,3) ego-warped candidates, target frame."""
    Nc: torch.Tensor
    """(K,P,3) their normals."""
    Sb: torch.Tensor
    """(K,P,3) box-warped candidates (ego, then the box's motion), target frame."""
    Nb: torch.Tensor
    """(K,P,3) their normals."""


@dataclass(frozen=True, eq=False)
class _Terms:
    """The loss of one iteration and its terms (scalar tensors)."""

    total: torch.Tensor
    """The sum of the terms below, what the step minimises."""
    bg: torch.Tensor
    """L_bg: the static share of every row times its ego-warped distance."""
    fg: torch.Tensor
    """L_fg: each box's members times their box-warped distance plus eps."""
    mass: torch.Tensor
    """The (negative) reward for points held by moving boxes."""
    heading: torch.Tensor
    """A moving box's heading along its motion."""
    yaw: torch.Tensor
    """Small per-box rotations."""
    dims: torch.Tensor
    """Log-sizes near the anchors'."""
    reverse: torch.Tensor | None
    """The target-to-warped term; None when it is off."""
    d_bg: torch.Tensor
    """(n,) truncated distance of every ego-warped source row (the alpha rules read it)."""


def _setup(src, src_normals, tgt, tgt_normals, ego_T0, anchors, init_motion, init_logit, config, index, sensor,
           fov, fix_ego=False) -> tuple[_Problem, _Params]:
    """Tensors and initial parameters of one optimisation (see ``optimize_motion``)."""
    K = len(anchors)
    f32 = torch.float32
    # Searches stop at tau + slack, beyond which every distance is capped at tau anyway (the
    # distance is at least |d| - slack); "no neighbour" (index m) points at a far sentinel row,
    # which costs exactly tau and pulls nothing.
    T = torch.as_tensor(np.concatenate([tgt, np.full((1, 3), 1e4)]), dtype=f32)  # (m+1, 3)
    rev_tgt = None
    if config.w_reverse > 0:
        rng = np.random.default_rng(0)
        sel = rng.choice(len(tgt), min(config.reverse_points, len(tgt)), replace=False)
        rev_tgt = T[torch.as_tensor(np.sort(sel))]  # (r, 3)
    if fov is not None:
        fov = (torch.as_tensor(np.asarray(fov[0], dtype=np.float64).reshape(-1), dtype=f32), float(fov[1]))
    prob = _Problem(
        config=config,
        S=torch.as_tensor(np.ascontiguousarray(src), dtype=f32),
        NS=torch.as_tensor(np.ascontiguousarray(src_normals), dtype=f32),
        T=T,
        NT=torch.as_tensor(np.concatenate([tgt_normals, [[0.0, 0.0, 1.0]]]), dtype=f32),
        R0=torch.as_tensor(ego_T0[:3, :3], dtype=f32),
        t0=torch.as_tensor(ego_T0[:3, 3], dtype=f32),
        A=torch.as_tensor(anchors, dtype=f32).reshape(K, 7),
        O=torch.as_tensor(np.asarray(sensor, dtype=np.float64), dtype=f32),
        fov=fov, index=index, src_tree=PointTree(src), rev_tgt=rev_tgt,
    )
    m0 = np.zeros((K, 3)) if init_motion is None else np.asarray(init_motion, dtype=np.float64).reshape(K, 3)
    l0 = np.full(K, config.initial_logit) if init_logit is None else np.asarray(init_logit, dtype=np.float64)
    params = _Params(
        w_e=torch.zeros(3, dtype=f32, requires_grad=not fix_ego),
        t_e=torch.zeros(3, dtype=f32, requires_grad=not fix_ego),
        off=torch.zeros(K, 3, dtype=f32, requires_grad=True),
        logsize=torch.zeros(K, 3, dtype=f32, requires_grad=True),
        dyaw=torch.zeros(K, dtype=f32, requires_grad=True),
        theta=torch.tensor(m0[:, 0], dtype=f32, requires_grad=True),
        tk=torch.tensor(m0[:, 1:3], dtype=f32, requires_grad=True),
        logit=torch.tensor(l0, dtype=f32, requires_grad=True),
    )
    return prob, params


def _optimizer(params: _Params, config: OptimizeConfig, fix_ego: bool = False) -> tuple[Adam, list[float]]:
    """Adam over the parameter groups, and each group's base learning rate (the project's own
    Adam: ``torch.optim`` costs 1.5 s of imports on a process's first fit, see :mod:`sfl_core.ops.adam`);
    ``fix_ego`` leaves the ego motion out."""
    groups = [] if fix_ego else [{"params": [params.w_e, params.t_e], "lr": config.lr_ego}]
    groups += [
        {"params": [params.off, params.logsize, params.dyaw], "lr": config.lr},
        {"params": [params.logit], "lr": config.lr_logit},
    ]
    if config.motion_solver == "adam":
        groups += [{"params": [params.tk], "lr": config.lr}, {"params": [params.theta], "lr": config.lr * 0.2}]
    return Adam(groups), [g["lr"] for g in groups]


def _schedule(opt: Adam, base_lr: list[float], config: OptimizeConfig, it: int, alpha: float) -> float:
    """Set this iteration's learning rates (polynomial decay); return its alpha (``anneal`` grows it)."""
    frac = it / max(config.iterations, 1)
    for g, lr0 in zip(opt.param_groups, base_lr):
        g["lr"] = lr0 * (1.0 - frac) ** config.lr_decay_power
    if config.alpha_rule == "anneal":
        alpha = config.alpha_start * (config.alpha / config.alpha_start) ** min(1.0, frac * 1.5)
    return alpha


def _refresh_candidates(prob: _Problem, match: _Matches, boxes: torch.Tensor) -> None:
    """Each box's candidate source rows: those inside it grown by ``candidate_margin``."""
    config = prob.config
    c_np = box_candidates(prob.src_tree, boxes.detach().double().numpy(), margin=config.candidate_margin,
                          max_points=config.max_candidates)
    match.cand = torch.as_tensor(c_np)  # (K, P)
    match.valid = match.cand >= 0
    match.safe = torch.where(match.valid, match.cand, torch.zeros_like(match.cand))
    match.S_cand = prob.S[match.safe]  # (K, P, 3)
    match.NS_cand = prob.NS[match.safe]
    match.cos_cand = _facing(match.S_cand, match.NS_cand, prob.O)  # (K, P)


def _move_candidates(prob: _Problem, params: _Params, match: _Matches, boxes: torch.Tensor, Re: torch.Tensor,
                     te: torch.Tensor, alpha: float) -> _Moved:
    """Memberships of the candidates and their ego- and box-warped positions."""
    w = soft_membership_gathered(match.S_cand, ~match.valid, boxes, alpha)  # (K, P)
    ce = boxes[:, :3] @ Re.T + te  # (K, 3) ego-moved box centres
    Rz, shift = params.box_motion()  # (K, 3, 3), (K, 3)
    Sc = match.S_cand @ Re.T + te  # (K, P, 3) ego-warped candidates
    Sb = _about_centres(Rz, Sc, ce, shift)  # (K, P, 3) box-warped candidates
    Nc = match.NS_cand @ Re.T  # (K, P, 3)
    Nb = torch.einsum("kij,kpj->kpi", Rz, Nc)  # (K, P, 3)
    return _Moved(w=w, ce=ce, shift=shift, Sc=Sc, Nc=Nc, Sb=Sb, Nb=Nb)


def _about_centres(Rz: torch.Tensor, Sc: torch.Tensor, ce: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Points ``Sc (K,P,3)`` turned by ``Rz (K,3,3)`` about ``ce (K,3)`` and moved by ``shift (K,3)``."""
    return torch.einsum("kij,kpj->kpi", Rz, Sc - ce[:, None]) + (ce + shift)[:, None]


def _refresh_matches(prob: _Problem, params: _Params, match: _Matches, Se: torch.Tensor,
                     moved: _Moved | None) -> _Moved | None:
    """New correspondences for the ego-warped rows ``Se (n,3)`` and the box-warped candidates;
    with the Gauss-Newton solver, the motion step on them (the boxes' candidates are warped
    again by the stepped motion, which is returned); the reverse term's hard warp."""
    config, K = prob.config, prob.K
    bound = config.truncation + config.tangential_slack
    gauss_newton = config.motion_solver == "gauss-newton"
    with torch.no_grad():
        match.idx_bg = torch.as_tensor(prob.index.query(Se.detach().numpy(), distance_upper_bound=bound)[1])
        if K and match.cand.numel():
            active = match.valid & (moved.w > 1e-3)  # (K, P)
            match.idx_fg = match.idx_bg[match.safe].clone()
            if bool(active.any()):
                q = moved.Sb.detach()[active].numpy()
                match.idx_fg[active] = torch.as_tensor(prob.index.query(q, distance_upper_bound=bound)[1])
            if gauss_newton:
                gw = moved.w.detach() * match.valid  # (K, P)
                if config.hidden_cost is not None:
                    # Points the motion turns away from the sensor have no match to pull.
                    hidden = _hidden(moved.Sb.detach(), moved.Nb.detach(), prob.O, prob.fov, config, match.cos_cand)
                    gw = gw * ~hidden
                centre = (moved.ce + moved.shift).detach()  # (K, 3) where the boxes' centres went
                step = _gauss_newton_motion(
                    moved.Sb.detach(), prob.T[match.idx_fg], prob.NT[match.idx_fg], centre, gw,
                    damping=config.gn_damping, trunc=config.gn_truncation, slack=config.tangential_slack,
                )  # (K, 3)
                params.theta.add_(step[:, 0])
                params.tk.add_(step[:, 1:3])
    if K and gauss_newton:
        Rz, shift = params.box_motion()
        moved = replace(moved, shift=shift, Sb=_about_centres(Rz, moved.Sc, moved.ce, shift),
                        Nb=torch.einsum("kij,kpj->kpi", Rz, moved.Nc))
    if prob.rev_tgt is not None:
        with torch.no_grad():
            _hard_warp(prob, params, match, Se, moved)
    # Matched target points and normals stay fixed until the next refresh.
    match.T_bg, match.NT_bg = prob.T[match.idx_bg], prob.NT[match.idx_bg]  # (n, 3)
    if K and match.cand.numel():
        match.T_fg, match.NT_fg = prob.T[match.idx_fg], prob.NT[match.idx_fg]  # (K, P, 3)
    return moved


def _hard_warp(prob: _Problem, params: _Params, match: _Matches, Se: torch.Tensor, moved: _Moved | None) -> None:
    """The reverse term's correspondences: each source row warped by its most likely
    explanation (its box's motion where that box claims it with w P above 1/2, else the ego
    motion), and the nearest such row of each reverse-term target point."""
    hard = Se.detach().clone()  # (n, 3)
    match.rev_box = match.rev_slot = match.rev_pts = None
    if prob.K and match.cand.numel():
        wp_d = (moved.w.detach() * torch.sigmoid(params.logit.detach())[:, None]).masked_fill(~match.valid, 0)
        best = torch.zeros(prob.n, dtype=torch.float32).scatter_reduce_(
            0, match.safe.flatten(), wp_d.flatten(), reduce="amax", include_self=True)  # (n,)
        is_best = (wp_d >= best[match.safe]) & (wp_d > 0.5) & match.valid  # (K, P)
        kk, pp = torch.nonzero(is_best, as_tuple=True)
        match.rev_box, match.rev_slot, match.rev_pts = kk, pp, match.safe[kk, pp]
        hard[match.rev_pts] = moved.Sb.detach()[kk, pp]
    from scipy.spatial import cKDTree

    match.rev_idx = torch.as_tensor(cKDTree(hard.numpy()).query(prob.rev_tgt.numpy())[1])  # (r,)


def _losses(prob: _Problem, params: _Params, match: _Matches, Se: torch.Tensor, Ne: torch.Tensor,
            boxes: torch.Tensor, Re: torch.Tensor, moved: _Moved | None) -> _Terms:
    """The loss (module docstring) of the ego-warped rows ``Se, Ne (n,3)`` and the moved candidates."""
    config, n, K = prob.config, prob.n, prob.K
    wn2, mix = config.normal_weight ** 2, config.point_to_point
    slack, tau = config.tangential_slack, config.truncation
    f32 = torch.float32
    d_bg = _robust(_pair_sq(Se, match.T_bg, Ne, match.NT_bg, wn2, mix, slack), tau)  # (n,)
    P = torch.sigmoid(params.logit)  # (K,)
    if K and match.cand.numel():
        d_fg = _robust(_pair_sq(moved.Sb, match.T_fg, moved.Nb, match.NT_fg, wn2, mix, slack), tau)  # (K, P)
        if config.hidden_cost is not None:
            unseen = torch.clamp(d_bg.detach()[match.safe], max=config.hidden_cost)  # (K, P)
            d_fg = torch.where(_hidden(moved.Sb, moved.Nb, prob.O, prob.fov, config, match.cos_cand), unseen, d_fg)
        wp = moved.w * P[:, None]  # (K, P)
        moving = torch.zeros(n, dtype=f32).index_add(0, match.safe.flatten(), wp.flatten())  # (n,)
        static = torch.clamp(1.0 - moving, min=0.0)
        fg = (wp * (d_fg + config.eps_motion)).sum() / n
        mass = -config.w_mass * wp.sum() / n
    else:
        static = torch.ones(n, dtype=f32)
        fg = mass = torch.zeros((), dtype=f32)
    bg = (static * d_bg).sum() / n
    if K:
        # The heading follows the motion, not the other way round: the motion is what the
        # data constrains, a heading fitted to one visible face is often off by 90 degrees.
        yaw_t = boxes[:, 6] + torch.atan2(Re[1, 0], Re[0, 0]).detach()  # (K,)
        t_d = params.tk.detach()
        cross = torch.cos(yaw_t) * t_d[:, 1] - torch.sin(yaw_t) * t_d[:, 0]
        heading = config.w_heading * (P.detach() * cross ** 2 / ((t_d ** 2).sum(1) + 0.04)).mean()
        yaw = config.w_yaw * (params.theta ** 2).mean()
        dims = config.w_dims * (params.logsize ** 2).sum(1).mean()
    else:
        heading = yaw = dims = torch.zeros((), dtype=f32)
    total = bg + fg + mass + heading + yaw + dims
    reverse = None
    if prob.rev_tgt is not None and match.rev_idx is not None:
        hard = Se
        if match.rev_pts is not None and len(match.rev_pts):
            hard = Se.index_put((match.rev_pts,), moved.Sb[match.rev_box, match.rev_slot])
        reverse = config.w_reverse * _robust(((prob.rev_tgt - hard[match.rev_idx]) ** 2).sum(-1), tau).mean()
        total = total + reverse
    return _Terms(total=total, bg=bg, fg=fg, mass=mass, heading=heading, yaw=yaw, dims=dims, reverse=reverse,
                  d_bg=d_bg)


def _update_alpha(config: OptimizeConfig, it: int, alpha: float, var0: float | None,
                  d_bg: torch.Tensor) -> tuple[float, float | None]:
    """The ``paper`` and ``official`` rules: alpha from the variance of the background distances
    ``d_bg (n,)`` against its first value ``var0``; returns the new alpha and ``var0``."""
    if config.alpha_rule not in ("paper", "official") or it % config.nn_every != 0:
        return alpha, var0
    var = float(d_bg.detach().var())
    if var0 is None:
        var0 = max(var, 1e-9)
    if config.alpha_rule == "paper":
        alpha = config.alpha * float(np.clip(math.sqrt(var / var0), 0.5, 2.0))
    else:
        alpha = float(np.clip(alpha * (1.02 if var < var0 else 0.95), config.alpha / 4, config.alpha * 4))
    return alpha, var0


def _should_stop(config: OptimizeConfig, it: int, history: list[float]) -> bool:
    """Whether the loss improved by less than ``early_stop_tol`` over the last window (tested on
    the last iteration before each correspondence refresh)."""
    w_ = config.early_stop_window
    if it > 2 * w_ and it % config.nn_every == config.nn_every - 1:
        old, new = np.mean(history[-2 * w_:-w_]), np.mean(history[-w_:])
        return bool(old - new < config.early_stop_tol * abs(old))
    return False


def optimize_motion(
    src: np.ndarray,
    src_normals: np.ndarray,
    tgt: np.ndarray,
    tgt_normals: np.ndarray,
    *,
    ego_T0: np.ndarray,
    anchors: np.ndarray,
    init_motion: np.ndarray | None = None,
    init_logit: np.ndarray | None = None,
    config: OptimizeConfig = OptimizeConfig(),
    index: NNIndex | None = None,
    on_step: Callable[[dict[str, Any]], None] | None = None,
    step_every: int = 10,
    sensor: tuple[float, float, float] = (0.0, 0.0, 0.0),
    fov: tuple[np.ndarray, float] | None = None,
    fix_ego: bool = False,
) -> OptimizeResult:
    """Optimise everything for one pair.

    src, src_normals: (n,3) float32 source points (non-ground, sampled) and unit normals, source
    frame, z up. tgt, tgt_normals: (m,3) float32 target points and normals, target frame.
    ego_T0: (4,4) initial ego transform (source -> target). anchors: (K,7) initial boxes in the
    source frame. init_motion: (K,3) initial [yaw, tx, ty] per box (default zeros). init_logit:
    (K,) initial motion logits (default ``config.initial_logit``). index: KD-tree over ``tgt``.
    on_step: called every ``step_every`` iterations with a dict (iteration, loss, ego_T, boxes,
    motion_prob, motion, warped); not called (and nothing extra computed) when None.
    sensor: (3,) the lidar's position in the source frame (and, the same offset, in the target's).
    fov: what the target's lidar covered (``distance.vertical_fov``): (lowest elevation per
    azimuth sector (B,), highest) in radians, for ``config.hidden_cost``; None = no limit.
    fix_ego: hold the ego motion at ``ego_T0`` (only the boxes are optimised; the result's
    ``ego_T`` is ``ego_T0`` to float32 precision).
    """
    n, K = len(src), len(anchors)
    if n == 0 or len(tgt) == 0:
        raise ValueError("optimisation needs non-empty source and target clouds")
    index = index or NNIndex(tgt.astype(np.float64))
    prob, params = _setup(src, src_normals, tgt, tgt_normals, ego_T0, anchors, init_motion, init_logit, config,
                          index, sensor, fov, fix_ego)
    opt, base_lr = _optimizer(params, config, fix_ego)
    empty = torch.zeros((K, 0), dtype=torch.long)
    match = _Matches(cand=empty, valid=torch.zeros((K, 0), dtype=torch.bool), safe=empty,
                     idx_bg=torch.zeros(n, dtype=torch.long), idx_fg=empty)
    alpha = config.alpha_start if config.alpha_rule == "anneal" else config.alpha
    var0 = None
    history: list[float] = []
    zero = torch.zeros((), dtype=torch.float32)
    terms = _Terms(total=zero, bg=zero, fg=zero, mass=zero, heading=zero, yaw=zero, dims=zero, reverse=None,
                   d_bg=zero)  # what an optimisation of 0 iterations reports
    it_done = 0

    for it in range(config.iterations):
        alpha = _schedule(opt, base_lr, config, it, alpha)
        new_candidates = it % config.candidates_every == 0
        refresh = new_candidates or it % config.nn_every == 0

        Re, te = params.ego(prob)  # (3, 3), (3,)
        Se = prob.S @ Re.T + te  # (n, 3) ego-warped source sample
        Ne = prob.NS @ Re.T  # (n, 3)
        boxes = params.boxes(prob)  # (K, 7)
        if new_candidates and K:
            _refresh_candidates(prob, match, boxes)
        moved = _move_candidates(prob, params, match, boxes, Re, te, alpha) if K else None  # (K, P, 3) warps
        if refresh:
            moved = _refresh_matches(prob, params, match, Se, moved)
        terms = _losses(prob, params, match, Se, Ne, boxes, Re, moved)

        opt.zero_grad()
        if terms.total.requires_grad:  # not with the ego motion held and no boxes
            terms.total.backward()
            opt.step()
        value = float(terms.total.detach())
        history.append(value)
        it_done = it + 1

        alpha, var0 = _update_alpha(config, it, alpha, var0, terms.d_bg)
        if on_step is not None and (it % step_every == 0 or it == config.iterations - 1):
            with torch.no_grad():
                on_step({
                    "iteration": it, "loss": value, "ego_T": _to_T(params.ego(prob)),
                    "boxes": params.boxes(prob).double().numpy(),
                    "motion_prob": torch.sigmoid(params.logit).double().numpy(),
                    "motion": params.motion().double().numpy(), "warped": Se.detach().numpy().copy(),
                })
        if _should_stop(config, it, history):
            break

    with torch.no_grad():
        out_terms = {} if terms.reverse is None else {"reverse": float(terms.reverse.detach())}
        out_terms.update({"bg": float(terms.bg), "fg": float(terms.fg), "mass": float(terms.mass),
                          "heading": float(terms.heading), "yaw": float(terms.yaw), "dims": float(terms.dims)})
        return OptimizeResult(
            ego_T=_to_T(params.ego(prob)), boxes=params.boxes(prob).double().numpy(),
            motion=params.motion().double().numpy(), motion_prob=torch.sigmoid(params.logit).double().numpy(),
            loss_history=np.asarray(history, dtype=np.float32), terms=out_terms, iterations=it_done,
            alpha=float(alpha),
        )


def _to_T(Rt) -> np.ndarray:
    R, t = Rt
    out = np.eye(4)
    out[:3, :3] = R.detach().double().numpy()
    out[:3, 3] = t.detach().double().numpy()
    U, _, Vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out
