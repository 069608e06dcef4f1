"""Rotations and rigid transforms: SO(3) exp/log, SE(3) helpers.

Conventions (as in :mod:`sfl_core.frames`): column vectors, ``p' = R @ p + t``; a rigid transform
is a ``(4,4)`` float64 matrix ``[[R, t], [0, 0, 0, 1]]``; a rotation vector ``omega (3,)`` is
``angle * unit_axis`` (right-hand rule, radians). Names read ``T_b_a``: maps points in frame ``a``
to frame ``b``, so ``T_c_a = se3_compose(T_c_b, T_b_a)``.

The numpy functions work on float64 and broadcast over leading dimensions ``(...)``. The ``_torch``
variants are differentiable (gradients stay finite at ``omega = 0``); torch is imported inside
them only, so importing this module stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

__all__ = [
    "hat",
    "vee",
    "so3_exp",
    "so3_log",
    "se3_compose",
    "se3_inverse",
    "make_transform",
    "yaw_rotation",
    "rotation_about_point",
    "is_rigid",
    "settle_transform",
    "hat_torch",
    "so3_exp_torch",
    "yaw_rotation_torch",
]

# Below this angle (radians) sin(t)/t and (1-cos t)/t^2 come from their Taylor series; the first
# dropped terms are t^6/5040 and t^6/40320, far below float64 resolution here.
_SMALL_ANGLE = 1e-3


def _as_float_array(name: str, x, trailing: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim < len(trailing) or arr.shape[arr.ndim - len(trailing):] != trailing:
        want = "(..., " + ", ".join(str(t) for t in trailing) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    return arr


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a vector: ``hat(v) @ x == cross(v, x)``.

    v: (..., 3) float. Returns (..., 3, 3) float64.
    """
    v = _as_float_array("v", v, (3,))
    out = np.zeros(v.shape[:-1] + (3, 3), dtype=np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def vee(M: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: the vector of the skew-symmetric part of ``M``.

    M: (..., 3, 3) float. Returns (..., 3) float64; for a non-skew ``M`` this is
    ``vee((M - M^T) / 2)``.
    """
    M = _as_float_array("M", M, (3, 3))
    return 0.5 * np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]],
        axis=-1,
    )


def _exp_coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``sin(t)/t`` and ``(1 - cos t)/t^2`` for angles ``t >= 0``, exact at 0."""
    small = theta < _SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    t2 = theta * theta
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t) / t)
    # 2 sin^2(t/2) / t^2 avoids the cancellation in 1 - cos(t) for moderate t.
    half = np.sin(0.5 * t) / t
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * half * half)
    return a, b


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector, by Rodrigues' formula.

    ``R = I + a hat(w) + b hat(w)^2`` with ``a = sin(t)/t``, ``b = (1 - cos t)/t^2``, ``t = |w|``;
    below ``t = 1e-3`` both coefficients come from their Taylor series, so ``so3_exp(0) == I``
    exactly and results near 0 are accurate to float64 resolution.

    omega: (..., 3) float, radians. Returns (..., 3, 3) float64, orthonormal, det +1.
    """
    omega = _as_float_array("omega", omega, (3,))
    theta = np.linalg.norm(omega, axis=-1)
    a, b = _exp_coefficients(theta)
    K = hat(omega)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (inverse of :func:`so3_exp`), angle in [0, pi].

    The angle is ``atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2)``, accurate at every angle.
    Away from pi the axis comes from the skew part (Taylor series of ``t / sin t`` near 0); near pi,
    where the skew part vanishes, it comes from the symmetric part ``(R + R^T)/2 - cos(t) I =
    (1 - cos t) u u^T``, with its sign taken from the skew part. At exactly pi either sign is valid.

    R: (..., 3, 3) float, a rotation (small deviations from orthonormality are tolerated).
    Returns (..., 3) float64.
    """
    R = _as_float_array("R", R, (3, 3))
    lead = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    v = vee(R)  # sin(t) * u
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(s, c)

    small = theta < _SMALL_ANGLE
    safe_s = np.where(small, 1.0, s)
    t2 = theta * theta
    scale = np.where(small, 1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0, theta / safe_s)
    omega = scale[..., None] * v

    near_pi = c < -0.5
    if np.any(near_pi):
        Rp, vp, cp, tp = R[near_pi], v[near_pi], c[near_pi], theta[near_pi]
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - cp[:, None, None] * np.eye(3)
        S /= (1.0 - cp)[:, None, None]  # now u u^T
        j = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        rows = np.arange(S.shape[0])
        u = S[rows, :, j] / np.sqrt(np.maximum(S[rows, j, j], 1e-300))[:, None]
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        sign = np.where(np.einsum("ni,ni->n", u, vp) < 0.0, -1.0, 1.0)
        omega[near_pi] = (sign * tp)[:, None] * u
    return omega.reshape(lead + (3,))


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``[[R, t], [0, 0, 0, 1]]``.

    R: (..., 3, 3) float; t: (..., 3) float (broadcast against R). Returns (..., 4, 4) float64.
    """
    R = _as_float_array("R", R, (3, 3))
    t = _as_float_array("t", t, (3,))
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(lead + (4, 4), dtype=np.float64)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_compose(*transforms: np.ndarray) -> np.ndarray:
    """Product of rigid transforms, left to right: ``se3_compose(T_c_b, T_b_a) == T_c_a``.

    The rightmost transform acts first. Each is (..., 4, 4) float (leading dims broadcast).
    Returns (..., 4, 4) float64 with the last row reset to exactly [0, 0, 0, 1].
    """
    if not transforms:
        raise ValueError("se3_compose needs at least one transform")
    out = _as_float_array("transforms[0]", transforms[0], (4, 4))
    for i, T in enumerate(transforms[1:], start=1):
        out = out @ _as_float_array(f"transforms[{i}]", T, (4, 4))
    out = np.array(out, dtype=np.float64)
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, ``[[R^T, -R^T t], [0, 1]]`` (no general matrix inverse).

    T: (..., 4, 4) float, rigid. Returns (..., 4, 4) float64.
    """
    T = _as_float_array("T", T, (4, 4))
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    t = T[..., :3, 3]
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def yaw_rotation(yaw) -> np.ndarray:
    """Rotation by ``yaw`` radians counter-clockwise about +z (z up; yaw 0 keeps +x).

    yaw: float or (...,) float. Returns (..., 3, 3) float64.
    """
    yaw = np.asarray(yaw, dtype=np.float64)
    if not np.all(np.isfinite(yaw)):
        raise ValueError("yaw has non-finite entries")
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(yaw.shape + (3, 3), dtype=np.float64)
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def rotation_about_point(R: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Rigid transform rotating by ``R`` about the pivot ``center``: ``[[R, c - R c], [0, 1]]``.

    The pivot is fixed: ``T @ [c, 1] == [c, 1]``. R: (..., 3, 3) float; center: (..., 3) float, in
    the frame the points are in. Returns (..., 4, 4) float64.
    """
    R = _as_float_array("R", R, (3, 3))
    c = _as_float_array("center", center, (3,))
    return make_transform(R, c - np.einsum("...ij,...j->...i", R, c))


def settle_transform(T: np.ndarray, *, decimals: int = 9) -> np.ndarray:
    """A ``(4,4)`` rigid transform rounded to ``decimals`` and projected back onto SE(3), ``(4,4)``.

    Solvers that sum in parallel (Open3D's ICP) can return results that differ in their last
    bits from run to run on the same input; rounding far below any meaningful precision (1e-9 m
    and rad by default) makes what follows reproducible, and the projection (nearest rotation,
    by SVD) removes both the rounding and the drift of repeated float products.
    """
    T = np.round(np.asarray(T, dtype=np.float64), decimals)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    return make_transform(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt, T[:3, 3])


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True when every ``(4,4)`` in ``T (..., 4, 4)`` is a proper rigid transform within ``atol``.

    Checks: finite entries, ``R^T R == I``, ``det R == +1`` and last row ``[0, 0, 0, 1]``.
    A wrong shape returns False (this is a predicate, not a validator).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[..., :3, :3]
    orth = np.allclose(np.swapaxes(R, -1, -2) @ R, np.eye(3), atol=atol)
    det = np.allclose(np.linalg.det(R), 1.0, atol=atol)
    last = np.allclose(T[..., 3, :], (0.0, 0.0, 0.0, 1.0), atol=atol)
    return bool(orth and det and last)


def hat_torch(v: "torch.Tensor") -> "torch.Tensor":
    """Differentiable :func:`hat`. v: (..., 3) tensor. Returns (..., 3, 3), same dtype/device."""
    import torch

    if v.shape[-1:] != (3,):
        raise ValueError(f"v must have shape (..., 3), got {tuple(v.shape)}")
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)],
        dim=-2,
    )


def so3_exp_torch(omega: "torch.Tensor") -> "torch.Tensor":
    """Differentiable :func:`so3_exp` (Rodrigues, Taylor series below 1e-3 rad).

    Gradients are finite at ``omega = 0`` (the optimiser starts there): the large-angle branch
    only ever sees angles >= 1e-3. omega: (..., 3) tensor, radians. Returns (..., 3, 3).
    """
    import torch

    if omega.shape[-1:] != (3,):
        raise ValueError(f"omega must have shape (..., 3), got {tuple(omega.shape)}")
    t2 = (omega * omega).sum(-1)
    small = t2 < _SMALL_ANGLE**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    a = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(theta) / theta)
    half = torch.sin(0.5 * theta) / theta
    b = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * half * half)
    K = hat_torch(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def yaw_rotation_torch(yaw: "torch.Tensor") -> "torch.Tensor":
    """Differentiable :func:`yaw_rotation`. yaw: (...,) tensor, radians. Returns (..., 3, 3)."""
    import torch

    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack(
        [torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1), torch.stack([zero, zero, one], -1)],
        dim=-2,
    )
