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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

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
    import torch

    return torch.clamp(torch.sqrt(sq + 1e-6), max=tau)


def _hidden(pts, normals, sensor, fov, config, was):
    """Which moved points (..., 3) the target's sensor cannot see, (...) bool: their normals face
    away from it or edge-on (cosine below ``config.hidden_cos``), or they lie outside its
    vertical field of view ``fov`` = (lowest per azimuth sector (B,) tensor, highest) elevation
    in radians, when given; ``was`` (...) is each point's cosine in the source, which the motion
    must lower by ``config.hidden_drop`` (see ``distance.hidden_from_sensor``)."""
    import torch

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
    import torch

    ray = sensor - pts
    return (normals * ray).sum(-1) / torch.sqrt((ray * ray).sum(-1) + 1e-9)


def _pair_sq(a, b, na, nb, wn2, mix, slack):
    """Squared distance between matched rows (..., 3).

    Point-to-plane along the target normal ``nb``; the tangential offset to the neighbour counts
    only beyond ``slack`` (m), so sliding along a surface is free but landing next to it is not;
    plus ``mix`` times the full point-to-point distance and ``wn2`` times the normal difference.
    """
    import torch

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
    import torch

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
    """
    import torch

    n, K = len(src), len(anchors)
    if n == 0 or len(tgt) == 0:
        raise ValueError("optimisation needs non-empty source and target clouds")
    index = index or NNIndex(tgt.astype(np.float64))
    f32 = torch.float32
    S = torch.as_tensor(np.ascontiguousarray(src), dtype=f32)  # (n, 3)
    NS = torch.as_tensor(np.ascontiguousarray(src_normals), dtype=f32)
    # Searches stop at tau + slack, beyond which every distance is capped at tau anyway (the
    # distance is at least |d| - slack); "no neighbour" (index m) points at a far sentinel row,
    # which costs exactly tau and pulls nothing.
    T = torch.as_tensor(np.concatenate([tgt, np.full((1, 3), 1e4)]), dtype=f32)  # (m+1, 3)
    NT = torch.as_tensor(np.concatenate([tgt_normals, [[0.0, 0.0, 1.0]]]), dtype=f32)
    R0 = torch.as_tensor(ego_T0[:3, :3], dtype=f32)
    t0 = torch.as_tensor(ego_T0[:3, 3], dtype=f32)
    A = torch.as_tensor(anchors, dtype=f32).reshape(K, 7)
    src_tree = PointTree(src)  # the candidate queries all run on the source sample
    O = torch.as_tensor(np.asarray(sensor, dtype=np.float64), dtype=f32)
    if fov is not None:
        fov = (torch.as_tensor(np.asarray(fov[0], dtype=np.float64).reshape(-1), dtype=f32), float(fov[1]))
    wn2 = config.normal_weight ** 2
    mix = config.point_to_point
    slack = config.tangential_slack
    tau = config.truncation
    bound = tau + slack

    # Parameters.
    w_e = torch.zeros(3, dtype=f32, requires_grad=True)
    t_e = torch.zeros(3, dtype=f32, requires_grad=True)
    off = torch.zeros(K, 3, dtype=f32, requires_grad=True)
    logsize = torch.zeros(K, 3, dtype=f32, requires_grad=True)
    dyaw = torch.zeros(K, dtype=f32, requires_grad=True)
    m0 = np.zeros((K, 3)) if init_motion is None else np.asarray(init_motion, dtype=np.float64).reshape(K, 3)
    theta = torch.tensor(m0[:, 0], dtype=f32, requires_grad=True)
    tk = torch.tensor(m0[:, 1:3], dtype=f32, requires_grad=True)
    l0 = np.full(K, config.initial_logit) if init_logit is None else np.asarray(init_logit, dtype=np.float64)
    logit = torch.tensor(l0, dtype=f32, requires_grad=True)
    groups = [
        {"params": [w_e, t_e], "lr": config.lr_ego},
        {"params": [off, logsize, dyaw], "lr": config.lr},
        {"params": [logit], "lr": config.lr_logit},
    ]
    if config.motion_solver == "adam":
        groups += [{"params": [tk], "lr": config.lr}, {"params": [theta], "lr": config.lr * 0.2}]
    opt = torch.optim.Adam(groups, fused=True)
    base_lr = [g["lr"] for g in groups]

    def ego():
        Re = so3_exp_torch(w_e) @ R0
        return Re, t0 + t_e

    def current_boxes():
        return torch.cat([A[:, :3] + off, A[:, 3:6] * torch.exp(logsize), (A[:, 6] + dyaw)[:, None]], dim=1)

    alpha = config.alpha_start if config.alpha_rule == "anneal" else config.alpha
    var0 = None
    cand = torch.zeros((K, 0), dtype=torch.long)
    cand_valid = torch.zeros((K, 0), dtype=torch.bool)
    cand_safe = cand
    idx_bg = torch.zeros(n, dtype=torch.long)
    idx_fg = cand
    rev_tgt = None
    if config.w_reverse > 0:
        rng = np.random.default_rng(0)
        sel = rng.choice(len(tgt), min(config.reverse_points, len(tgt)), replace=False)
        rev_tgt = T[torch.as_tensor(np.sort(sel))]
    rev_idx = None
    rev_box = rev_slot = rev_pts = None
    history: list[float] = []
    terms: dict[str, float] = {}
    it_done = 0
    zero = torch.zeros((), dtype=f32)
    loss_bg = loss_fg = loss_mass = loss_head = loss_yaw = loss_dims = zero

    for it in range(config.iterations):
        frac = it / max(config.iterations, 1)
        for g, lr0 in zip(opt.param_groups, base_lr):
            g["lr"] = lr0 * (1.0 - frac) ** config.lr_decay_power
        if config.alpha_rule == "anneal":
            alpha = config.alpha_start * (config.alpha / config.alpha_start) ** min(1.0, frac * 1.5)

        Re, te = ego()
        Se = S @ Re.T + te  # (n, 3)
        Ne = NS @ Re.T
        boxes = current_boxes()  # (K, 7)

        new_candidates = it % config.candidates_every == 0
        if new_candidates and K:
            c_np = box_candidates(src_tree, boxes.detach().double().numpy(), margin=config.candidate_margin,
                                  max_points=config.max_candidates)
            cand = torch.as_tensor(c_np)
            cand_valid = cand >= 0  # (K, P)
            cand_safe = torch.where(cand_valid, cand, torch.zeros_like(cand))
            S_cand = S[cand_safe]  # (K, P, 3) source points of each box's candidates (constant)
            NS_cand = NS[cand_safe]
            cos_cand = _facing(S_cand, NS_cand, O)  # how they face the sensor in the source
        if K:
            w = soft_membership_gathered(S_cand, ~cand_valid, boxes, alpha)  # (K, P)
            ce = boxes[:, :3] @ Re.T + te  # (K, 3) ego-moved box centres
            Rz = yaw_rotation_torch(theta)  # (K, 3, 3)
            shift = torch.cat([tk, torch.zeros(K, 1, dtype=f32)], dim=1)  # (K, 3)
            Sc = S_cand @ Re.T + te  # (K, P, 3) ego-warped candidates
            Sb = torch.einsum("kij,kpj->kpi", Rz, Sc - ce[:, None]) + (ce + shift)[:, None]  # (K, P, 3)
            Nc = NS_cand @ Re.T
            Nb = torch.einsum("kij,kpj->kpi", Rz, Nc)  # (K, P, 3)

        if it % config.nn_every == 0 or new_candidates:
            with torch.no_grad():
                idx_bg = torch.as_tensor(index.query(Se.detach().numpy(), distance_upper_bound=bound)[1])
                if K and cand.numel():
                    active = cand_valid & (w > 1e-3)
                    idx_fg = idx_bg[cand_safe].clone()
                    if bool(active.any()):
                        q = Sb.detach()[active].numpy()
                        idx_fg[active] = torch.as_tensor(index.query(q, distance_upper_bound=bound)[1])
                    if config.motion_solver == "gauss-newton":
                        gw = w.detach() * cand_valid
                        if config.hidden_cost is not None:
                            # Points the motion turns away from the sensor have no match to pull.
                            gw = gw * ~_hidden(Sb.detach(), Nb.detach(), O, fov, config, cos_cand)
                        step = _gauss_newton_motion(
                            Sb.detach(), T[idx_fg], NT[idx_fg], (ce + shift).detach(),
                            gw, damping=config.gn_damping, trunc=config.gn_truncation,
                            slack=slack,
                        )  # (K, 3)
                        theta.add_(step[:, 0])
                        tk.add_(step[:, 1:3])
        if K and (it % config.nn_every == 0 or new_candidates) and config.motion_solver == "gauss-newton":
            Rz = yaw_rotation_torch(theta)
            shift = torch.cat([tk, torch.zeros(K, 1, dtype=f32)], dim=1)
            Sb = torch.einsum("kij,kpj->kpi", Rz, Sc - ce[:, None]) + (ce + shift)[:, None]
            Nb = torch.einsum("kij,kpj->kpi", Rz, Nc)
        with torch.no_grad():
            if it % config.nn_every == 0 or new_candidates:
                if rev_tgt is not None:
                    # Hard warp: each source point by its most likely explanation.
                    hard = Se.detach().clone()
                    rev_box = rev_slot = rev_pts = None
                    if K and cand.numel():
                        wp_d = (w.detach() * torch.sigmoid(logit.detach())[:, None]).masked_fill(~cand_valid, 0)
                        best = torch.zeros(n, dtype=f32).scatter_reduce_(
                            0, cand_safe.flatten(), wp_d.flatten(), reduce="amax", include_self=True)
                        is_best = (wp_d >= best[cand_safe]) & (wp_d > 0.5) & cand_valid
                        kk, pp = torch.nonzero(is_best, as_tuple=True)
                        rev_box, rev_slot, rev_pts = kk, pp, cand_safe[kk, pp]
                        hard[rev_pts] = Sb.detach()[kk, pp]
                    from scipy.spatial import cKDTree
                    rev_idx = torch.as_tensor(cKDTree(hard.numpy()).query(rev_tgt.numpy())[1])

        if it % config.nn_every == 0 or new_candidates:
            # Matched target points and normals stay fixed until the next refresh.
            T_bg, NT_bg = T[idx_bg], NT[idx_bg]
            if K and cand.numel():
                T_fg, NT_fg = T[idx_fg], NT[idx_fg]
        d_bg = _robust(_pair_sq(Se, T_bg, Ne, NT_bg, wn2, mix, slack), tau)  # (n,)
        P = torch.sigmoid(logit)  # (K,)
        if K and cand.numel():
            d_fg = _robust(_pair_sq(Sb, T_fg, Nb, NT_fg, wn2, mix, slack), tau)  # (K, P)
            if config.hidden_cost is not None:
                unseen = torch.clamp(d_bg.detach()[cand_safe], max=config.hidden_cost)
                d_fg = torch.where(_hidden(Sb, Nb, O, fov, config, cos_cand), unseen, d_fg)
            wp = w * P[:, None]  # (K, P)
            moving = torch.zeros(n, dtype=f32).index_add(0, cand_safe.flatten(), wp.flatten())
            static = torch.clamp(1.0 - moving, min=0.0)
            loss_fg = (wp * (d_fg + config.eps_motion)).sum() / n
            loss_mass = -config.w_mass * wp.sum() / n
        else:
            static = torch.ones(n, dtype=f32)
            loss_fg = loss_mass = torch.zeros((), dtype=f32)
        loss_bg = (static * d_bg).sum() / n
        if K:
            # The heading follows the motion, not the other way round: the motion is what the
            # data constrains, a heading fitted to one visible face is often off by 90 degrees.
            yaw_t = boxes[:, 6] + torch.atan2(Re[1, 0], Re[0, 0]).detach()
            t_d = tk.detach()
            cross = torch.cos(yaw_t) * t_d[:, 1] - torch.sin(yaw_t) * t_d[:, 0]
            loss_head = config.w_heading * (P.detach() * cross ** 2 / ((t_d ** 2).sum(1) + 0.04)).mean()
            loss_yaw = config.w_yaw * (theta ** 2).mean()
            loss_dims = config.w_dims * (logsize ** 2).sum(1).mean()
        else:
            loss_head = loss_yaw = loss_dims = torch.zeros((), dtype=f32)
        loss = loss_bg + loss_fg + loss_mass + loss_head + loss_yaw + loss_dims
        if rev_tgt is not None and rev_idx is not None:
            hard = Se
            if rev_pts is not None and len(rev_pts):
                hard = Se.index_put((rev_pts,), Sb[rev_box, rev_slot])
            loss_rev = config.w_reverse * _robust(((rev_tgt - hard[rev_idx]) ** 2).sum(-1), tau).mean()
            loss = loss + loss_rev
            terms["reverse"] = float(loss_rev.detach())

        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        value = float(loss.detach())
        history.append(value)
        it_done = it + 1

        if it % config.nn_every == 0 and config.alpha_rule in ("paper", "official"):
            var = float(d_bg.detach().var())
            if var0 is None:
                var0 = max(var, 1e-9)
            if config.alpha_rule == "paper":
                alpha = config.alpha * float(np.clip(math.sqrt(var / var0), 0.5, 2.0))
            else:
                alpha = float(np.clip(alpha * (1.02 if var < var0 else 0.95), config.alpha / 4, config.alpha * 4))

        if on_step is not None and (it % step_every == 0 or it == config.iterations - 1):
            with torch.no_grad():
                on_step({
                    "iteration": it, "loss": value,
                    "ego_T": _to_T(ego()), "boxes": current_boxes().double().numpy(),
                    "motion_prob": torch.sigmoid(logit).double().numpy(),
                    "motion": torch.cat([theta[:, None], tk], dim=1).double().numpy(),
                    "warped": Se.detach().numpy().copy(),
                })

        w_ = config.early_stop_window
        if it > 2 * w_ and it % config.nn_every == config.nn_every - 1:
            old, new = np.mean(history[-2 * w_:-w_]), np.mean(history[-w_:])
            if old - new < config.early_stop_tol * abs(old):
                break

    with torch.no_grad():
        terms.update({"bg": float(loss_bg), "fg": float(loss_fg), "mass": float(loss_mass),
                      "heading": float(loss_head), "yaw": float(loss_yaw), "dims": float(loss_dims)})
        motion = torch.stack([theta, tk[:, 0], tk[:, 1]], dim=1).double().numpy() if K else np.zeros((0, 3))
        return OptimizeResult(
            ego_T=_to_T(ego()), boxes=current_boxes().double().numpy() if K else np.zeros((0, 7)),
            motion=motion, motion_prob=torch.sigmoid(logit).double().numpy(),
            loss_history=np.asarray(history, dtype=np.float32), terms=terms, iterations=it_done,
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
