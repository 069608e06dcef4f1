"""Point-to-plane ICP restricted to a planar rigid motion: a yaw about a fixed centre and an x-y shift.

A vehicle between two scans 0.1 s apart turns about the vertical and moves in the ground plane;
its height, roll and pitch do not change in any way the scans could show. Restricting the fit to
those three degrees of freedom keeps a handful of points on one face from tilting the estimate,
and the fit reuses the caller's KD-tree over the target (a full 6-DOF ICP library call builds a
tree of the target on every call, which dominated the cost of refining many small objects).

The motion ``m = [yaw, tx, ty]`` maps a point p to ``Rz(yaw) (p - c) + c + [tx, ty, 0]`` for the
centre ``c``: the per-box motion convention of the labeller (about the box's ego-moved centre).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .knn import NNIndex
from .robust import tukey_weights

__all__ = ["planar_icp", "planar_step", "apply_planar_motion"]


def apply_planar_motion(points: np.ndarray, centre: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """``points (P,3)`` moved by ``motion [yaw, tx, ty]`` about ``centre (3,)``, ``(P,3)`` float64."""
    c, s = np.cos(motion[0]), np.sin(motion[0])
    d = np.asarray(points, dtype=np.float64) - centre
    out = np.empty_like(d)
    out[:, 0] = c * d[:, 0] - s * d[:, 1] + centre[0] + motion[1]
    out[:, 1] = s * d[:, 0] + c * d[:, 1] + centre[1] + motion[2]
    out[:, 2] = d[:, 2] + centre[2]
    return out


def planar_icp(
    points: np.ndarray,
    index: NNIndex,
    tgt_normals: np.ndarray,
    *,
    centre: np.ndarray,
    init: np.ndarray = np.zeros(3),
    distances: Sequence[float] = (0.5, 0.25, 0.1),
    iterations: int = 20,
    tol: float = 1e-5,
    fit_yaw: bool = True,
) -> np.ndarray:
    """Robust point-to-plane ICP of ``points`` onto the target, over ``[yaw, tx, ty]``.

    points: (P,3) float source points, already in the target's frame up to the motion sought
    (e.g. ego-warped), metres, z up. index: KD-tree over the (M,3) target points;
    tgt_normals: (M,3) their unit normals. centre: (3,) the rotation centre (same frame).
    init: starting motion [yaw (rad), tx, ty (m)]. distances: correspondence distances (m) of
    the stages, coarse to fine; each stage weights residuals with Tukey's biweight of width
    half the distance. iterations: at most this many Gauss-Newton steps per stage; a stage
    ends early once a step moves less than ``tol`` (rad or m).
    fit_yaw: False keeps the yaw at ``init`` and fits the x-y shift alone (small objects, whose few
    points cannot tell a turn from noise).
    Returns the motion ``(3,)`` float64. With fewer than 3 correspondences a stage keeps its
    starting motion (there is nothing to fit).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    if np.shape(tgt_normals) != (index.n, 3):
        raise ValueError(f"tgt_normals must have shape ({index.n}, 3), got {np.shape(tgt_normals)}")
    c = np.asarray(centre, dtype=np.float64).reshape(3)
    m = np.asarray(init, dtype=np.float64).reshape(3).copy()
    if len(pts) == 0 or index.n == 0:
        return m
    tgt = index.target[:, :3]
    for dist in distances:
        k = dist / 2.0
        for _ in range(iterations):
            y = apply_planar_motion(pts, c, m)
            _, idx = index.query(y, distance_upper_bound=dist)
            ok = idx < index.n
            if ok.sum() < 3:
                break
            step = planar_step(y[ok], tgt[idx[ok]], tgt_normals[idx[ok]], c, m, k, fit_yaw=fit_yaw)
            m += step
            if np.abs(step).max() < tol:
                break
    return m


def planar_step(moved: np.ndarray, q: np.ndarray, nq: np.ndarray, centre: np.ndarray, motion: np.ndarray,
                width: float, *, fit_yaw: bool = True, scale: np.ndarray | None = None) -> np.ndarray:
    """One robust Gauss-Newton step of point-to-plane ICP over ``[yaw, tx, ty]``, ``(3,)`` float64
    (its yaw 0 when not ``fit_yaw``).

    moved: (C,3) source points under ``motion`` (target frame); q, nq: (C,3) their target
    correspondences and unit normals; centre: (3,) the rotation centre; width: the Tukey
    biweight's width (residuals beyond it do not pull). scale: optional (C,) factor on each
    correspondence's Jacobian (a residual that moves ``scale`` times as fast as the motion).
    """
    r = ((moved - q) * nq).sum(1)  # (C,) point-to-plane residuals
    w = tukey_weights(r, width)
    d = moved - (centre + np.array([motion[1], motion[2], 0.0]))  # offsets from the moved centre
    a = np.stack([nq[:, 1] * d[:, 0] - nq[:, 0] * d[:, 1], nq[:, 0], nq[:, 1]], axis=1)  # (C, 3)
    if scale is not None:
        a = a * scale[:, None]
    if not fit_yaw:
        a = a[:, 1:]
    H = (a * w[:, None]).T @ a
    g = (a * w[:, None]).T @ r
    H[np.diag_indices(len(H))] += 1e-6 * (1.0 + w.sum())
    step = -np.linalg.solve(H, g)
    return step if fit_yaw else np.concatenate([[0.0], step])
