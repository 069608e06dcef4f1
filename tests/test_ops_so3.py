"""Tests for sfl_core.ops.so3 against scipy's Rotation and matrix exponential."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from sfl_core.ops import so3

# Angles that stress the branches: exactly 0, the Taylor threshold (1e-3) on both sides, and pi.
EDGE_ANGLES = [0.0, 1e-15, 1e-12, 1e-8, 1e-4, 1e-3 - 1e-12, 1e-3 + 1e-12, 0.1, 1.0, 2.0, 2.5,
               np.pi - 1e-2, np.pi - 1e-6, np.pi - 1e-10, np.pi]


def unit_axes(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_hat_is_cross_product_and_vee_inverts_it():
    rng = np.random.default_rng(0)
    v, x = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    H = so3.hat(v)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", H, x), np.cross(v, x), atol=1e-14)
    np.testing.assert_allclose(H, -np.swapaxes(H, 1, 2))
    np.testing.assert_allclose(so3.vee(H), v)


def test_exp_matches_scipy_rotvec():
    w = Rotation.random(500, random_state=1).as_rotvec()
    w[:10] *= 1e-6
    R = so3.so3_exp(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)


def test_exp_is_a_proper_rotation():
    w = np.random.default_rng(2).normal(scale=2.0, size=(300, 3))
    R = so3.so3_exp(w)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_exp_small_angles_exact_and_finite():
    np.testing.assert_array_equal(so3.so3_exp(np.zeros(3)), np.eye(3))
    np.testing.assert_array_equal(so3.so3_log(np.eye(3)), np.zeros(3))
    axes = unit_axes(len(EDGE_ANGLES), 3)
    for theta, u in zip(EDGE_ANGLES, axes):
        w = theta * u
        R = so3.so3_exp(w)
        assert np.all(np.isfinite(R))
        # The matrix exponential of the skew matrix is the definition of exp.
        np.testing.assert_allclose(R, expm(so3.hat(w)), atol=1e-14, rtol=0)
        if theta < 1e-2:
            # First-order part must be exact to well below 1e-12 near 0.
            np.testing.assert_allclose(R - np.eye(3), expm(so3.hat(w)) - np.eye(3), atol=1e-18 + 1e-12 * theta)


def test_log_inverts_exp_at_every_angle():
    axes = unit_axes(len(EDGE_ANGLES) * 20, 4)
    thetas = np.repeat(EDGE_ANGLES, 20)
    w = thetas[:, None] * axes
    R = so3.so3_exp(w)
    w2 = so3.so3_log(R)
    np.testing.assert_allclose(so3.so3_exp(w2), R, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(w2, axis=1), thetas, atol=1e-9)
    # Below pi the vector itself is recovered; at pi either sign is the same rotation.
    below = thetas < np.pi - 1e-6
    np.testing.assert_allclose(w2[below], w[below], atol=1e-9)
    at_pi = thetas == np.pi
    err = np.minimum(np.abs(w2[at_pi] - w[at_pi]).max(1), np.abs(w2[at_pi] + w[at_pi]).max(1))
    assert err.max() < 1e-12


def test_log_matches_scipy_for_random_rotations():
    R = Rotation.random(500, random_state=5)
    np.testing.assert_allclose(so3.so3_log(R.as_matrix()), R.as_rotvec(), atol=1e-12)
    one = so3.so3_log(R.as_matrix()[0])
    assert one.shape == (3,)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3),
    st.floats(0.0, np.pi),
)
def test_exp_log_round_trip_property(axis, theta):
    u = np.asarray(axis) / np.linalg.norm(axis)
    R = so3.so3_exp(theta * u)
    np.testing.assert_allclose(so3.so3_exp(so3.so3_log(R)), R, atol=1e-13)


def test_se3_compose_inverse_and_make_transform():
    rng = np.random.default_rng(6)
    Rs = Rotation.random(3, random_state=6).as_matrix()
    ts = rng.normal(size=(3, 3))
    T_b_a, T_c_b, T_d_c = (so3.make_transform(R, t) for R, t in zip(Rs, ts))
    p = rng.normal(size=3)
    apply = lambda T, x: T[:3, :3] @ x + T[:3, 3]  # noqa: E731
    T_c_a = so3.se3_compose(T_c_b, T_b_a)
    np.testing.assert_allclose(apply(T_c_a, p), apply(T_c_b, apply(T_b_a, p)), atol=1e-13)
    np.testing.assert_allclose(so3.se3_compose(T_d_c, T_c_b, T_b_a), T_d_c @ T_c_b @ T_b_a, atol=1e-13)
    np.testing.assert_allclose(so3.se3_inverse(T_c_a), np.linalg.inv(T_c_a), atol=1e-13)
    np.testing.assert_allclose(so3.se3_compose(so3.se3_inverse(T_b_a), T_b_a), np.eye(4), atol=1e-14)
    batch = so3.make_transform(Rs, ts)
    assert batch.shape == (3, 4, 4)
    np.testing.assert_allclose(so3.se3_inverse(batch)[1], np.linalg.inv(batch[1]), atol=1e-13)


def test_yaw_rotation_and_rotation_about_point():
    np.testing.assert_allclose(so3.yaw_rotation(np.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(so3.yaw_rotation([0.3, 1.2]), so3.so3_exp([[0, 0, 0.3], [0, 0, 1.2]]), atol=1e-15)
    c = np.array([5.0, -2.0, 1.0])
    T = so3.rotation_about_point(so3.yaw_rotation(0.7), c)
    np.testing.assert_allclose(T[:3, :3] @ c + T[:3, 3], c, atol=1e-13)  # the pivot stays put
    p = c + np.array([1.0, 0.0, 0.5])
    q = T[:3, :3] @ p + T[:3, 3]
    np.testing.assert_allclose(q - c, [np.cos(0.7), np.sin(0.7), 0.5], atol=1e-13)
    assert so3.is_rigid(T)


def test_is_rigid_rejects_non_rigid():
    T = so3.make_transform(Rotation.random(random_state=7).as_matrix(), [1.0, 2.0, 3.0])
    assert so3.is_rigid(T)
    assert so3.is_rigid(np.stack([T, np.eye(4)]))
    scaled, mirrored, bad_row, nan = T.copy(), T.copy(), T.copy(), T.copy()
    scaled[:3, :3] *= 1.01
    mirrored[:3, 0] *= -1
    bad_row[3, 0] = 0.1
    nan[0, 3] = np.nan
    for bad in (scaled, mirrored, bad_row, nan, np.eye(3)):
        assert not so3.is_rigid(bad)


def test_bad_shapes_raise_value_error():
    with pytest.raises(ValueError, match=r"omega must have shape \(\.\.\., 3\)"):
        so3.so3_exp(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"R must have shape"):
        so3.so3_log(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        so3.so3_exp([np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="at least one"):
        so3.se3_compose()


def test_torch_exp_matches_numpy_and_has_finite_gradients_at_zero():
    w = np.concatenate([np.zeros((1, 3)), 1e-5 * unit_axes(3, 8), np.random.default_rng(8).normal(size=(6, 3))])
    wt = torch.tensor(w, dtype=torch.float64, requires_grad=True)
    R = so3.so3_exp_torch(wt)
    np.testing.assert_allclose(R.detach().numpy(), so3.so3_exp(w), atol=1e-14)
    R.sum().backward()
    assert torch.isfinite(wt.grad).all()
    # R x = x + w cross x to first order, so d(R e1)/dw at w = 0 is -hat(e1).
    zero = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    J = torch.autograd.functional.jacobian(lambda v: so3.so3_exp_torch(v)[:, 0], zero)
    np.testing.assert_allclose(J.numpy(), -so3.hat([1.0, 0.0, 0.0]), atol=1e-14)
    for point in (torch.zeros(3, dtype=torch.float64), torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)):
        assert torch.autograd.gradcheck(so3.so3_exp_torch, (point.clone().requires_grad_(),))
    yaw = torch.tensor([0.4, -2.0], dtype=torch.float64)
    np.testing.assert_allclose(so3.yaw_rotation_torch(yaw).numpy(), so3.yaw_rotation(yaw.numpy()), atol=1e-15)
    np.testing.assert_allclose(so3.hat_torch(torch.tensor(w)).numpy(), so3.hat(w))


def test_settle_transform_absorbs_last_bit_noise_and_stays_rigid():
    from sfl_core.ops.so3 import is_rigid, make_transform, settle_transform, so3_exp

    rng = np.random.default_rng(0)
    for _ in range(20):
        T = make_transform(so3_exp(rng.normal(size=3) * 0.1), rng.normal(size=3))
        noisy = T + rng.normal(size=(4, 4)) * 1e-15 * np.r_[np.ones((3, 4)), np.zeros((1, 4))]
        a, b = settle_transform(T), settle_transform(noisy)
        np.testing.assert_array_equal(a, b)
        assert is_rigid(a, atol=1e-12)
        np.testing.assert_allclose(a, T, atol=2e-9)
