"""The ego motion: its robust initial estimate (:func:`estimate_ego`) and its final polish on the
rows the fit calls static (:func:`polish_ego`, with :func:`off_plane_part`, the share of the
polish the kept boxes take).

The initial estimate keeps the best of several hypotheses, each refined, by a robust score.

Plain ICP from the identity is not safe: on an already ego-compensated pair it drifts off the
identity, pulled by moving objects, and on scenes where many points move it locks onto them. So
the initialiser scores candidate transforms by the labeller's truncated distance (mostly
point-to-plane, see :mod:`sfl_core.labeller.distance`: points with no correspondence, such as
movers or newly seen surfaces, cost a constant and cannot pull; and sliding along a wall, which
a LiDAR's ring pattern makes look like a better point-to-point match than staying, earns
nothing) and keeps the best of:

- the identity (no motion) and a coarse search over forward/sideways translations and yaw (the
  motion of a vehicle between two scans 0.1 s apart), scored on a subsample;
- robust point-to-plane ICP (open3d, Tukey kernel) with shrinking correspondence distances,
  started from the best coarse hypothesis and from the identity.

Given a pose ego motion (``prior``: from the scans' poses or the pair file), the initial estimate
starts from it instead: the prior itself and robust ICP from it (with and without the widest
stage), scored the same way; no coarse search.

The gradient optimiser refines the kept transform together with the boxes. Once the boxes are
decided, the polish runs a robust point-to-plane ICP of the static rows (ground included by
default: it pins down height, roll and pitch) from the optimised transform.

:func:`ego_disagreement` measures how far two ego motions are apart (translation in metres,
rotation angle in degrees), e.g. the poses' and the fit's.
"""

from __future__ import annotations

import numpy as np

from ..frames import apply_transform
from ..ops.knn import NNIndex
from ..ops.so3 import make_transform, se3_compose, se3_inverse, settle_transform, so3_log, yaw_rotation
from ..types import ScanPair
from .config import EgoInitConfig, PolishConfig
from .distance import plane_residual


def _arange(spec: tuple[float, float, float]) -> np.ndarray:
    start, stop, step = spec
    n = int(round((stop - start) / step)) + 1 if step > 0 else 1
    return start + step * np.arange(max(n, 1))


def coarse_candidates(config: EgoInitConfig) -> np.ndarray:
    """All coarse-search transforms, (C,4,4) float64, the identity first."""
    out = [np.eye(4)]
    for yaw in np.radians(_arange(config.search_yaw_deg)):
        R = yaw_rotation(yaw)
        for dx in _arange(config.search_forward):
            for dy in _arange(config.search_lateral):
                if dx == 0 and dy == 0 and yaw == 0:
                    continue
                out.append(make_transform(R, np.array([dx, dy, 0.0])))
    return np.stack(out)


def area_weights(src: np.ndarray) -> np.ndarray:
    """Per-point weights proportional to the surface area a point stands for, ``(n,)``, mean 1.

    A spinning LiDAR's point density falls with the square of the range, so a plain mean over
    points is dominated by whatever is near the sensor, often vehicles driving alongside. The
    static world is most of the scene by area, not by point count; weighting by range^2
    (clipped to 2-40 m) scores hypotheses per unit of surface.
    """
    r2 = np.clip(np.einsum("ij,ij->i", src[:, :2], src[:, :2]), 4.0, 1600.0)
    return r2 / r2.mean()


def robust_score(T: np.ndarray, src: np.ndarray, index: NNIndex, tgt_normals: np.ndarray, tau: float) -> float:
    """Area-weighted mean truncated distance (:func:`~sfl_core.labeller.distance.plane_residual`)
    of T @ src to the target; lower is better."""
    d = plane_residual(apply_transform(T, src, dtype=np.float64), index, tgt_normals, mix=0.01, tau=tau)
    return float((d * area_weights(src)).mean())


def estimate_ego(
    src: np.ndarray,
    tgt: np.ndarray,
    *,
    config: EgoInitConfig = EgoInitConfig(),
    tgt_normals: np.ndarray | None = None,
    index: NNIndex | None = None,
    prior: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Initial ego transform mapping ``src`` into ``tgt``'s frame.

    src: (n,3) float32 source points (non-ground), sensor frame of scan 1, z up.
    tgt: (m,3) float32 target points (non-ground), sensor frame of scan 2.
    tgt_normals: (m,3) optional target normals (estimated when absent).
    index: optional KD-tree over ``tgt`` to reuse.
    prior: (4,4) optional ego motion to start from (source -> target, e.g. from poses): the
    hypotheses are then the prior and robust ICP from it, not the identity and the coarse search.
    Returns ``(T (4,4) float64, report)`` where report holds the score of every hypothesis family.
    """
    import open3d as o3d

    if len(src) < 10 or len(tgt) < 10:
        raise ValueError(f"too few points to estimate the ego motion ({len(src)} source, {len(tgt)} target)")
    tau = config.score_truncation
    index = index or NNIndex(tgt.astype(np.float64))
    if tgt_normals is None:
        from ..preprocess.normals import estimate_normals

        tgt_normals = estimate_normals(tgt, knn=config.normals_knn)
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.astype(np.float64)))
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt.astype(np.float64)))
    pt.normals = o3d.utility.Vector3dVector(tgt_normals.astype(np.float64))
    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(max_iteration=config.icp_iterations)

    def icp(start: np.ndarray, distances) -> np.ndarray:
        T = start.copy()
        for dist in distances:
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
            T = np.asarray(reg.registration_icp(ps, pt, dist, T, est, criteria).transformation)
        return T

    if prior is not None:
        prior = np.asarray(prior, dtype=np.float64)
        hypotheses = [("prior", prior), ("icp_from_prior", icp(prior, config.icp_distances))]
        if len(config.icp_distances) > 1:
            hypotheses.append(("fine_icp_from_prior", icp(prior, config.icp_distances[1:])))
        return _best(hypotheses, src, index, tgt_normals, tau, {})

    rng = np.random.default_rng(0)
    sub = src if len(src) <= config.score_points else src[rng.choice(len(src), config.score_points, replace=False)]

    cands = coarse_candidates(config)
    moved = np.einsum("cij,nj->cni", cands[:, :3, :3], sub) + cands[:, None, :3, 3]  # (C, n, 3)
    d = plane_residual(moved.reshape(-1, 3), index, tgt_normals, mix=0.01, tau=tau)
    scores = (d.reshape(len(cands), -1) * area_weights(sub)).mean(axis=1)
    best_coarse = int(np.argmin(scores))
    report = {"identity": float(scores[0]), "coarse": float(scores[best_coarse])}

    hypotheses = [("identity", np.eye(4)), ("coarse", cands[best_coarse])]
    start = cands[best_coarse]
    T = icp(start, config.icp_distances)
    hypotheses.append(("icp_from_coarse", T))
    if best_coarse != 0:
        hypotheses.append(("icp_from_identity", icp(np.eye(4), config.icp_distances)))
    # Refinement that left the coarse candidate's cell (more than half a grid step) may have been
    # pulled there by points moving together: refine the candidate again from its finer stages.
    step = 0.5 * max(config.search_forward[2], config.search_lateral[2])
    turn = np.radians(0.5 * config.search_yaw_deg[2])
    rel = np.linalg.inv(start) @ T
    left = np.linalg.norm(rel[:2, 3]) > step or abs(np.arctan2(rel[1, 0], rel[0, 0])) > turn
    if config.fine_from_coarse and len(config.icp_distances) > 1 and left:
        hypotheses.append(("fine_icp_from_coarse", icp(start, config.icp_distances[1:])))
    return _best(hypotheses, src, index, tgt_normals, tau, report)


def _best(hypotheses: list[tuple[str, np.ndarray]], src: np.ndarray, index: NNIndex, tgt_normals: np.ndarray,
          tau: float, report: dict) -> tuple[np.ndarray, dict]:
    """The hypothesis with the lowest :func:`robust_score` on every source point, and ``report``
    with each one's score (``NAME_full``) and the ``chosen`` name."""
    best_name, best_T, best_score = "", np.eye(4), np.inf
    for name, T in hypotheses:
        s = robust_score(T, src, index, tgt_normals, tau)
        report[f"{name}_full"] = s
        if s < best_score:
            best_name, best_T, best_score = name, T, s
    report["chosen"] = best_name
    return settle_transform(best_T), report


def ego_disagreement(T_ref: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """How far apart two ego motions (4,4), both source -> target, are: ``(translation m,
    rotation deg)`` of ``inv(T_ref) @ T``.

    The translation is ``|t - t_ref|`` (the relative transform's translation is that vector
    rotated by ``R_ref^T``, so its length is the same), the rotation the angle of
    ``R_ref^T R`` (:func:`~sfl_core.ops.so3.so3_log`), in [0, 180].
    """
    delta = se3_compose(se3_inverse(T_ref), T)
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(delta[:3, :3]))))


def off_plane_part(delta: np.ndarray) -> np.ndarray:
    """The part of a near-identity rigid transform ``delta (4,4)`` that is not a planar motion:
    its rotation with the yaw taken out (roll and pitch) and its z translation, ``(4,4)``."""
    out = np.eye(4)
    yaw = float(np.arctan2(delta[1, 0], delta[0, 0]))
    out[:3, :3] = yaw_rotation(-yaw) @ delta[:3, :3]
    out[2, 3] = delta[2, 3]
    return out


def polish_ego(
    ego_T: np.ndarray, pair: ScanPair, static1: np.ndarray, config: PolishConfig, *, ground2: np.ndarray
) -> tuple[np.ndarray, dict]:
    """Robust point-to-plane ICP of the static source rows onto the target, from ``ego_T``.

    ego_T: (4,4) source -> target. pair: the two scans, every row of their files, sensor frame,
    z up. static1: (N,) bool rows of pc1 to use; ground2: (M,) bool fitted ground of pc2 (target
    rows are restricted the same way: ground kept when ``config.with_ground``). Returns the
    polished ``(4,4)`` float64 transform and a report (ICP fitness and the shift in metres, or
    why it was skipped).
    """
    import open3d as o3d

    def cloud(points, mask):
        p = points[mask].astype(np.float64)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        return pc.voxel_down_sample(config.voxel)

    lim = config.crop_limit
    in2 = pair.valid2 & (np.abs(pair.pc2[:, 0]) < lim) & (np.abs(pair.pc2[:, 1]) < lim)
    if not config.with_ground:
        in2 &= ~ground2
    src, tgt = cloud(pair.pc1, static1), cloud(pair.pc2, in2)
    if len(src.points) < 50 or len(tgt.points) < 50:
        return ego_T, {"skipped": "too few static points"}
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    reg = o3d.pipelines.registration
    T = ego_T.copy()
    for dist in config.distances:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
        res = reg.registration_icp(src, tgt, dist, T, est, reg.ICPConvergenceCriteria(
            relative_fitness=config.tolerance, relative_rmse=config.tolerance, max_iteration=config.iterations))
        T = np.array(res.transformation)
    T = settle_transform(T)
    delta = np.linalg.inv(ego_T) @ T
    return T, {"fitness": float(res.fitness), "shift_m": float(np.linalg.norm(delta[:3, 3]))}
