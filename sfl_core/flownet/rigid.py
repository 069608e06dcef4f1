"""A differentiable weighted rigid fit: the rotation and translation that best map matched points.

Given source points ``a_i``, their matches ``b_i`` and weights ``w_i >= 0``, find ``R, t``
minimising ``sum_i w_i |R a_i + t - b_i|^2``. Horn's closed form (1987): with the weighted
centroids removed, the best rotation is the unit quaternion of the largest eigenvalue of a
symmetric 4x4 matrix built from the cross-covariance ``S = sum_i w_i a_i b_i^T``. It is used here
rather than the SVD of ``S`` because the SVD's gradient divides by the differences of *every*
pair of singular values, which come close whenever the scene's spread is similar along two axes
(a ring of points round the sensor); the eigenvector's gradient only depends on the gap below the
largest eigenvalue, which is large whenever the rotation is well determined.

Frames: column vectors, ``b = R a + t``; computed in float64 and returned in the input dtype.
"""

from __future__ import annotations

import torch


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions ``(w, x, y, z)`` -> (..., 3, 3) rotation matrices."""
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def weighted_rigid_fit(src: torch.Tensor, dst: torch.Tensor, weight: torch.Tensor, *,
                       eps: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor]:
    """``(R (B, 3, 3), t (B, 3))`` minimising ``sum_i w_i |R src_i + t - dst_i|^2`` per batch item.

    src, dst: (B, N, 3) matched points (same frame convention as the output); weight: (B, N) >= 0,
    not all zero (a batch item whose weights sum to zero gets uniform weights). Differentiable in
    all three inputs.
    """
    if src.ndim != 3 or src.shape[-1] != 3 or dst.shape != src.shape or weight.shape != src.shape[:2]:
        raise ValueError(f"src, dst must be (B, N, 3) and weight (B, N), got {tuple(src.shape)}, "
                         f"{tuple(dst.shape)}, {tuple(weight.shape)}")
    dtype = src.dtype
    a, b, w = src.double(), dst.double(), weight.double().clamp_min(0.0)
    total = w.sum(dim=1, keepdim=True)  # (B, 1)
    w = torch.where(total > eps, w / total.clamp_min(eps), torch.full_like(w, 1.0 / w.shape[1]))
    ca = (w.unsqueeze(-1) * a).sum(dim=1)  # (B, 3)
    cb = (w.unsqueeze(-1) * b).sum(dim=1)
    a0, b0 = a - ca.unsqueeze(1), b - cb.unsqueeze(1)
    S = torch.einsum("bn,bni,bnj->bij", w, a0, b0)  # (B, 3, 3)
    sxx, sxy, sxz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    syx, syy, syz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    szx, szy, szz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    N = torch.stack([
        sxx + syy + szz, syz - szy, szx - sxz, sxy - syx,
        syz - szy, sxx - syy - szz, sxy + syx, szx + sxz,
        szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy,
        sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz,
    ], dim=-1).reshape(-1, 4, 4)
    _, vectors = torch.linalg.eigh(N)  # ascending eigenvalues
    q = vectors[..., -1]  # (B, 4), the largest eigenvalue's eigenvector
    R = quaternion_to_matrix(q)
    t = cb - torch.einsum("bij,bj->bi", R, ca)
    return R.to(dtype), t.to(dtype)
