"""Tests for sfl_core.ops.membership: dense vs a per-point oracle, sparse vs dense (gradients too)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sfl_core.ops import boxes as ob
from sfl_core.ops.membership import box_candidates, soft_membership_dense, soft_membership_sparse


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def naive_membership(points, boxes, alpha) -> np.ndarray:
    """The paper's formula, one point and one box at a time, as a plain difference of sigmoids."""
    out = np.zeros((len(boxes), len(points)))
    for k, b in enumerate(boxes):
        c, s = math.cos(b[6]), math.sin(b[6])
        a = alpha[k] if np.ndim(alpha) else alpha
        for i, p in enumerate(points):
            dx, dy, dz = p[0] - b[0], p[1] - b[1], p[2] - b[2]
            q = (c * dx + s * dy, -s * dx + c * dy, dz)
            w = 1.0
            for axis in range(3):
                half = b[3 + axis] / 2
                w *= sigmoid(a * (q[axis] + half)) - sigmoid(a * (q[axis] - half))
            out[k, i] = w
    return out


def scene(seed: int = 0, k: int = 5, n: int = 300):
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([
        rng.uniform(-3, 3, (k, 2)), rng.uniform(-0.3, 0.3, k),
        rng.uniform(1.0, 4.0, (k, 2)), rng.uniform(1.0, 2.0, k), rng.uniform(-np.pi, np.pi, k),
    ])
    points = rng.uniform([-5, -5, -1.5], [5, 5, 1.5], (n, 3))
    return points, boxes


def test_dense_matches_per_point_oracle():
    points, boxes = scene(1, k=4, n=120)
    alpha = np.array([2.0, 8.0, 8.0, 30.0])
    got = soft_membership_dense(points, torch.tensor(boxes), torch.tensor(alpha))
    assert got.shape == (4, 120)
    np.testing.assert_allclose(got.numpy(), naive_membership(points, boxes, alpha), atol=1e-12)
    f32 = torch.float32
    scalar = soft_membership_dense(torch.tensor(points, dtype=f32), torch.tensor(boxes, dtype=f32), 8.0)
    assert scalar.dtype == torch.float32
    np.testing.assert_allclose(scalar.numpy(), naive_membership(points, boxes, 8.0), atol=1e-5)


def test_known_answers_and_agreement_with_hard_membership():
    b = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, 0.8]])
    half = b[0, 3:6] / 2
    R = ob.yaw_to_matrix(b[0, 6])
    local = np.array([[0, 0, 0], [0.99 * half[0], 0, 0], [1.01 * half[0], 0, 0], [0, -1.01 * half[1], 0],
                      [0, 0, 0.99 * half[2]], [0, 0, -1.01 * half[2]]])
    pts = local @ R.T + b[0, :3]
    w = soft_membership_dense(pts, torch.tensor(b), 1e4)[0].numpy()
    np.testing.assert_allclose(w, [1, 1, 0, 0, 1, 0], atol=1e-6)
    np.testing.assert_array_equal(ob.points_in_boxes(pts, b), [0, 0, -1, -1, 0, -1])
    # A face point gets 1/2 per axis: the sigmoid is centred on the face.
    face = np.array([[half[0], 0, 0]]) @ R.T + b[0, :3]
    assert soft_membership_dense(face, torch.tensor(b), 1e4)[0, 0].item() == pytest.approx(0.5, abs=1e-6)
    # With a steep slope, rounding the soft weight reproduces points_in_boxes away from the faces.
    points, boxes = scene(2, k=6, n=2000)
    soft = soft_membership_dense(points, torch.tensor(boxes), 1e5).numpy()
    hard = ob.points_in_boxes_mask(points, boxes).T
    local = ob.boxes_to_local(points, boxes)
    clear = np.all(np.abs(np.abs(local) - boxes[:, None, 3:6] / 2) > 1e-3, axis=-1)
    assert np.count_nonzero(hard & clear) > 50
    np.testing.assert_array_equal((soft > 0.5)[clear], hard[clear])


def test_far_outside_is_tiny_but_finite_with_finite_gradients():
    boxes = torch.tensor([[0.0, 0, 0, 2, 2, 2, 0.3]], dtype=torch.float64, requires_grad=True)
    w = soft_membership_dense(np.array([[30.0, 0, 0], [0, 0, 0]]), boxes, 8.0)
    assert 0 < w[0, 0].item() < 1e-90 and w[0, 1].item() > 0.99
    w.sum().backward()
    assert torch.isfinite(boxes.grad).all()


def box_params(boxes: np.ndarray):
    centre = torch.tensor(boxes[:, :3], requires_grad=True)
    log_size = torch.tensor(np.log(boxes[:, 3:6]), requires_grad=True)
    yaw = torch.tensor(boxes[:, 6], requires_grad=True)
    alpha = torch.tensor(np.full(len(boxes), 6.0), requires_grad=True)
    return centre, log_size, yaw, alpha


def assemble(centre, log_size, yaw):
    return torch.cat([centre, log_size.exp(), yaw[:, None]], dim=1)


def test_sparse_equals_dense_values_and_gradients():
    points, boxes = scene(3, k=6, n=400)
    cand = box_candidates(points, boxes, margin=0.75)
    assert cand.shape[0] == 6 and np.any(cand == -1)
    cand_t = torch.from_numpy(cand)
    weights = torch.tensor(np.random.default_rng(4).random(cand.shape))
    valid = cand_t >= 0

    params_s = box_params(boxes)
    sparse = soft_membership_sparse(points, assemble(*params_s[:3]), params_s[3], cand_t)
    assert sparse.shape == cand.shape
    assert torch.all(sparse[~valid] == 0)
    (weights * sparse).sum().backward()

    params_d = box_params(boxes)
    dense = soft_membership_dense(points, assemble(*params_d[:3]), params_d[3])
    gathered = torch.where(valid, torch.gather(dense, 1, cand_t.clamp(min=0)), torch.zeros(()))
    (weights * gathered).sum().backward()

    np.testing.assert_allclose(sparse.detach().numpy(), gathered.detach().numpy(), rtol=1e-13, atol=1e-15)
    for name, ps, pd in zip(("centre", "log_size", "yaw", "alpha"), params_s, params_d):
        assert ps.grad is not None and torch.any(ps.grad != 0), name
        np.testing.assert_allclose(ps.grad.numpy(), pd.grad.numpy(), rtol=1e-10, atol=1e-13, err_msg=name)


def test_dense_gradcheck():
    points, boxes = scene(5, k=2, n=15)
    pts = torch.tensor(points)
    b = torch.tensor(boxes, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: soft_membership_dense(pts, x, 3.0), (b,))


def test_sparse_accepts_n_as_padding_and_rejects_other_indices():
    points, boxes = scene(6, k=2, n=10)
    bt = torch.tensor(boxes)
    cand = torch.tensor([[0, 3, 10], [9, -1, -1]])
    out = soft_membership_sparse(points, bt, 4.0, cand)
    dense = soft_membership_dense(points, bt, 4.0)
    np.testing.assert_allclose(out.numpy(), [[dense[0, 0], dense[0, 3], 0], [dense[1, 9], 0, 0]])
    with pytest.raises(ValueError, match=r"point indices in \[0, 10\) or the padding"):
        soft_membership_sparse(points, bt, 4.0, torch.tensor([[0, 11], [0, -2]]))
    with pytest.raises(ValueError, match="alpha must be positive"):
        soft_membership_sparse(points, bt, torch.tensor([1.0, 0.0]), cand)
    with pytest.raises(ValueError, match=r"candidates must have shape \(K, P\) with K = 2"):
        soft_membership_sparse(points, bt, 4.0, cand[:1])
    with pytest.raises(ValueError, match="boxes must be a torch tensor"):
        soft_membership_dense(points, boxes, 4.0)
    assert soft_membership_sparse(points, bt, 4.0, torch.zeros((2, 0), dtype=torch.int64)).shape == (2, 0)


def test_box_candidates_match_hard_membership_with_margin():
    points, boxes = scene(7, k=8, n=1500)
    cand = box_candidates(points, boxes, margin=0.4)
    mask = ob.points_in_boxes_mask(points, boxes, margin=0.4)
    assert cand.dtype == np.int64 and cand.shape == (8, mask.sum(axis=0).max())
    for k in range(8):
        row = cand[k][cand[k] >= 0]
        np.testing.assert_array_equal(row, np.flatnonzero(mask[:, k]))  # sorted, exact set
    capped = box_candidates(points, boxes, margin=0.4, max_points=20, seed=3)
    assert capped.shape == (8, 20)
    for k in range(8):
        row = capped[k][capped[k] >= 0]
        assert len(row) == min(20, mask[:, k].sum()) and set(row) <= set(np.flatnonzero(mask[:, k]))
        assert np.all(np.diff(row) > 0)
    np.testing.assert_array_equal(capped, box_candidates(points, boxes, margin=0.4, max_points=20, seed=3))
    assert not np.array_equal(capped, box_candidates(points, boxes, margin=0.4, max_points=20, seed=4))
    assert box_candidates(points, np.zeros((0, 7)), margin=0.1).shape == (0, 0)
    with pytest.raises(ValueError, match="max_points"):
        box_candidates(points, boxes, margin=0.1, max_points=0)


def test_sparse_mass_on_real_kitti_scan(shared_data):
    d = shared_data / "3dsflabelling" / "lidarKITTI_Scene_Flow_Example" / "00_pair_0"
    if not (d / "pc1_raw.npy").is_file():
        pytest.skip("KITTI example pair is absent")
    pts = np.load(d / "pc1_raw.npy")
    anchors = np.load(d / "anchors.npy").astype(np.float64)  # official [x, y, z, w, l, h, heading]
    bx = np.column_stack([anchors[:, :3], anchors[:, 4], anchors[:, 3], anchors[:, 5], anchors[:, 6] + np.pi / 2])
    cand = box_candidates(pts, bx, margin=0.5)
    w = soft_membership_sparse(pts, torch.tensor(bx, dtype=torch.float32), 50.0, torch.from_numpy(cand))
    hard = np.bincount(ob.points_in_boxes(pts, bx) + 1, minlength=len(bx) + 1)[1:]
    # With a steep slope the soft mass of each box is close to its hard point count.
    mass = w.sum(dim=1).numpy()
    assert hard.sum() > 1000
    np.testing.assert_allclose(mass, hard, atol=0.1 * hard.max())
    assert abs(mass.sum() - hard.sum()) < 0.05 * hard.sum()


def test_gathered_variant_equals_sparse():
    import numpy as np
    import torch

    from sfl_core.ops.membership import box_candidates, soft_membership_gathered, soft_membership_sparse

    rng = np.random.default_rng(3)
    pts = rng.uniform(-6, 6, size=(300, 3)).astype(np.float32)
    boxes_np = np.array([[0, 0, 0, 4, 2, 1.5, 0.3], [3, -2, 0.5, 2, 1, 1, -1.0]])
    cand = torch.as_tensor(box_candidates(pts, boxes_np, margin=1.0))
    boxes = torch.tensor(boxes_np, dtype=torch.float32, requires_grad=True)
    P = torch.as_tensor(pts)
    ref = soft_membership_sparse(P, boxes, 4.0, cand)
    pad = cand < 0
    got = soft_membership_gathered(P[torch.where(pad, torch.zeros_like(cand), cand)], pad, boxes, 4.0)
    torch.testing.assert_close(got, ref)
    g_ref, = torch.autograd.grad(ref.sum(), boxes)
    g_got, = torch.autograd.grad(got.sum(), boxes)
    torch.testing.assert_close(g_got, g_ref)
