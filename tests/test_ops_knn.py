"""Tests for sfl_core.ops.knn: the KD-tree path against brute force, torch distances and gradients."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from sfl_core.ops import knn


def brute_force(src: np.ndarray, target: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    d = np.sqrt(((src[:, None, :] - target[None, :, :]) ** 2).sum(-1))  # (M, N), fine at 200 points
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, idx, axis=1), idx


@pytest.mark.parametrize("dim", [3, 6])
def test_query_matches_brute_force(dim):
    rng = np.random.default_rng(dim)
    target = rng.normal(size=(200, dim)).astype(np.float32)
    src = rng.normal(size=(150, dim)).astype(np.float32)
    index = knn.NNIndex(target)
    dist, idx = index.query(src)
    want_d, want_i = brute_force(src.astype(np.float64), target.astype(np.float64))
    assert dist.shape == idx.shape == (150,) and idx.dtype == np.int64
    np.testing.assert_array_equal(idx, want_i[:, 0])
    np.testing.assert_allclose(dist, want_d[:, 0], rtol=1e-12)
    d3, i3 = index.query(src, k=3, workers=2)
    want_d, want_i = brute_force(src.astype(np.float64), target.astype(np.float64), k=3)
    assert i3.shape == (150, 3)
    np.testing.assert_array_equal(i3, want_i)
    np.testing.assert_allclose(d3, want_d, rtol=1e-12)
    np.testing.assert_array_equal(knn.nearest(src, target), want_i[:, 0])
    np.testing.assert_array_equal(knn.nearest(src, index), want_i[:, 0])


def test_distance_bound_reports_n_and_inf():
    target = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    index = knn.NNIndex(target)
    dist, idx = index.query(np.array([[0.5, 0, 0], [5.0, 0, 0], [9.0, 0, 0]]), distance_upper_bound=1.5)
    np.testing.assert_array_equal(idx, [0, 2, 1])
    assert dist[1] == np.inf and dist[0] == pytest.approx(0.5)
    empty = knn.NNIndex(np.zeros((0, 3)))
    d, i = empty.query(np.ones((2, 3)))
    np.testing.assert_array_equal(i, [0, 0])  # N = 0: "no neighbour" for every query
    assert np.all(np.isinf(d))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: knn.NNIndex(np.zeros((5, 4))), r"target must have shape \(N, 3\) or \(N, 6\)"),
        (lambda: knn.NNIndex(np.array([[0.0, 0, np.nan]])), "1 rows with non-finite"),
        (lambda: knn.NNIndex(np.zeros((5, 3))).query(np.zeros((2, 6))), r"src must have shape \(N, 3\)"),
        (lambda: knn.NNIndex(np.zeros((5, 3))).query(np.zeros((2, 3)), k=0), "k must be a positive integer"),
        (lambda: knn.NNIndex(np.zeros((5, 3), dtype=np.int64)), "float array"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_gathered_sq_distance_values_and_gradients():
    rng = np.random.default_rng(1)
    target_np = rng.normal(size=(200, 3))
    src_np = rng.normal(size=(120, 3))
    idx_np = knn.nearest(src_np, target_np)
    src = torch.tensor(src_np, requires_grad=True)
    target = torch.tensor(target_np, requires_grad=True)
    idx = torch.from_numpy(idx_np)
    d2 = knn.gathered_sq_distance(src, target, idx)
    np.testing.assert_allclose(d2.detach().numpy(), brute_force(src_np, target_np)[0][:, 0] ** 2, rtol=1e-12)
    weights = torch.tensor(rng.random(120))
    (weights * d2).sum().backward()
    diff = src_np - target_np[idx_np]
    np.testing.assert_allclose(src.grad.numpy(), 2 * weights.numpy()[:, None] * diff, rtol=1e-12)
    # Several sources can share a target point; their gradients add up there.
    want_t = np.zeros_like(target_np)
    np.add.at(want_t, idx_np, -2 * weights.numpy()[:, None] * diff)
    np.testing.assert_allclose(target.grad.numpy(), want_t, rtol=1e-12, atol=1e-15)
    assert len(np.unique(idx_np)) < len(idx_np)


def test_gathered_sq_distance_rejects_bad_indices():
    src, target = torch.zeros(4, 3), torch.zeros(5, 3)
    with pytest.raises(ValueError, match="drop 'no neighbour' entries"):
        knn.gathered_sq_distance(src, target, torch.tensor([0, 1, 2, 5]))
    with pytest.raises(ValueError, match=r"idx must have shape \(4,\)"):
        knn.gathered_sq_distance(src, target, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="same D"):
        knn.gathered_sq_distance(src, torch.zeros(5, 6), torch.tensor([0, 1, 2, 3]))


def test_nearest_sq_distance_follows_the_moving_source():
    rng = np.random.default_rng(2)
    target_np = rng.normal(size=(200, 6))
    index = knn.NNIndex(target_np)
    src = torch.tensor(rng.normal(size=(50, 6)), requires_grad=True)
    d2, idx = knn.nearest_sq_distance(src, index)
    np.testing.assert_allclose(d2.detach().numpy(), brute_force(src.detach().numpy(), target_np)[0][:, 0] ** 2)
    d2.sum().backward()
    np.testing.assert_allclose(src.grad.numpy(), 2 * (src.detach().numpy() - target_np[idx.numpy()]))
    with pytest.raises(ValueError, match="no target points"):
        knn.nearest_sq_distance(src, knn.NNIndex(np.zeros((0, 6))))


def test_importing_ops_does_not_import_torch():
    code = "import sys, sfl_core.ops; assert 'torch' not in sys.modules, 'torch was imported'"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_real_av2_pair_nearest_neighbour_medians(shared_data):
    path = shared_data / "av2-api" / "derived" / "7fab2350_315966265259836000_pair.npz"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    with np.load(path) as z:
        pc1, pc2, flow = z["pc1"], z["pc2"], z["flow"]
    index = knn.NNIndex(pc2)
    d0, _ = index.query(pc1, workers=2)
    d1, _ = index.query(pc1 + flow, workers=2)
    # The data README's figures: 0.074 m before the ground-truth flow, 0.041 m after.
    assert np.median(d0) == pytest.approx(0.074, abs=0.002)
    assert np.median(d1) == pytest.approx(0.041, abs=0.002)
