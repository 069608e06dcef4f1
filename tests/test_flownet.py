"""The scene flow network's pieces against naive references: kNN indices, the graph convolution,
candidate matching, the weighted rigid fit, the model's shapes and its prediction over a whole scan."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from sfl_core.flownet.graph import gather, knn_indices
from sfl_core.flownet.layers import EdgeConv
from sfl_core.flownet.matching import candidate_match
from sfl_core.flownet.model import FLOWNET_PRESETS, FlowNetConfig, SceneFlowNet
from sfl_core.flownet.rigid import weighted_rigid_fit


def test_knn_indices_match_brute_force_and_pad_small_clouds():
    rng = np.random.default_rng(0)
    q, r = rng.normal(size=(2, 200, 3)), rng.normal(size=(2, 150, 3))
    idx = knn_indices(q, r, 5).numpy()
    d = np.linalg.norm(q[:, :, None] - r[:, None], axis=-1)  # (B, N, M), brute force on a small cloud
    np.testing.assert_array_equal(np.sort(idx, axis=-1), np.sort(np.argsort(d, axis=-1)[:, :, :5], axis=-1))
    small = knn_indices(q[:, :4], r[:, :3], 5).numpy()
    assert small.shape == (2, 4, 5) and (small[:, :, 3:] == small[:, :, 2:3]).all()
    with pytest.raises(ValueError, match="positive integer"):
        knn_indices(q, r, 0)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        knn_indices(q[0], r[0], 2)


def test_edgeconv_equals_the_per_edge_formula_gradients_included():
    torch.manual_seed(0)
    conv = EdgeConv(6, 6).double()
    pos = torch.randn(2, 40, 3, dtype=torch.float64, requires_grad=True)
    f = torch.randn(2, 40, 6, dtype=torch.float64, requires_grad=True)
    idx = knn_indices(pos, pos, 5)
    out = conv(f, pos, idx)
    # Naive: the EdgeConv on concatenated edge terms, one (i, j) pair at a time.
    rel = gather(pos, idx) - pos.unsqueeze(2)
    h = conv.offset(rel) + conv.centre(f).unsqueeze(2) + gather(conv.neighbour(f), idx)
    naive = conv.act(h).max(dim=2).values
    naive = conv.act(conv.norm(conv.out(naive))) + f
    torch.testing.assert_close(out, naive)
    g1 = torch.autograd.grad(out.square().sum(), (f, pos))
    g2 = torch.autograd.grad(naive.square().sum(), (f, pos))
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b)


def test_candidate_match_is_the_softmax_mean_of_the_candidates():
    torch.manual_seed(1)
    u1 = torch.nn.functional.normalize(torch.randn(1, 30, 8), dim=-1)
    u2 = torch.nn.functional.normalize(torch.randn(1, 50, 8), dim=-1)
    pos1, pos2 = torch.randn(1, 30, 3), torch.randn(1, 50, 3)
    cand = knn_indices(pos1, pos2, 6)
    temp, sigma = torch.tensor(0.3), torch.tensor(0.7)
    match, prob = candidate_match(u1, u2, pos2, cand, temp, query=pos1, sigma=sigma)
    for i in (0, 7, 29):
        c = cand[0, i]
        s = u2[0, c] @ u1[0, i] / temp - ((pos2[0, c] - pos1[0, i]) ** 2).sum(-1) / (2 * sigma**2)
        w = torch.softmax(s, 0)
        torch.testing.assert_close(prob[0, i], w)
        torch.testing.assert_close(match[0, i], (w[:, None] * pos2[0, c]).sum(0))
    with pytest.raises(ValueError, match="both query and sigma"):
        candidate_match(u1, u2, pos2, cand, temp, query=pos1)


def test_weighted_rigid_fit_recovers_a_transform_and_ignores_zero_weight_outliers():
    rng = np.random.default_rng(2)
    R = Rotation.from_rotvec([0.05, -0.02, 0.4]).as_matrix()
    t = np.array([1.2, -0.3, 0.05])
    a = rng.uniform(-30, 30, (1, 500, 3))
    b = a @ R.T + t
    w = np.ones((1, 500))
    b[0, :50] += rng.normal(0, 3, (50, 3))  # outliers, weighted out
    w[0, :50] = 0.0
    R_fit, t_fit = weighted_rigid_fit(torch.from_numpy(a), torch.from_numpy(b), torch.from_numpy(w))
    np.testing.assert_allclose(R_fit[0].numpy(), R, atol=1e-9)
    np.testing.assert_allclose(t_fit[0].numpy(), t, atol=1e-8)


def test_weighted_rigid_fit_has_finite_gradients_on_an_isotropic_ring():
    """A ring of points round the sensor has two equal spreads: the SVD's gradient would divide by
    zero there, Horn's eigenvector does not."""
    ang = torch.linspace(0, 2 * np.pi, 65, dtype=torch.float64)[:-1]
    a = torch.stack([10 * ang.cos(), 10 * ang.sin(), torch.zeros_like(ang)], -1).unsqueeze(0)
    b = (a + torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64)).requires_grad_(True)
    w = torch.ones(1, 64, dtype=torch.float64, requires_grad=True)
    R, t = weighted_rigid_fit(a, b, w)
    (R.sum() + t.sum()).backward()
    assert torch.isfinite(b.grad).all() and torch.isfinite(w.grad).all()
    torch.testing.assert_close(t[0], torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("preset", sorted(FLOWNET_PRESETS))
def test_every_network_preset_runs_and_counts_its_parameters(preset):
    torch.manual_seed(0)
    model = SceneFlowNet(preset)
    pc1 = torch.randn(2, 128, 3) * 5
    out = model(pc1, pc1 + torch.tensor([0.5, 0.0, 0.0]))
    assert out.flow.shape == (2, 128, 3) and out.R.shape == (2, 3, 3) and out.confidence.shape == (2, 128)
    out.flow.sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    assert model.n_parameters() == sum(p.numel() for p in model.parameters())
    if preset == "default":
        assert 40_000 < model.n_parameters() < 150_000


def test_network_config_round_trips_and_rejects_bad_values():
    cfg = FLOWNET_PRESETS["default"]
    assert FlowNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="k_graph"):
        FlowNetConfig(k_graph=0)
    with pytest.raises(ValueError, match="rigid_sigmas_m"):
        FlowNetConfig(rigid_sigmas_m=())
    with pytest.raises(ValueError, match="unknown flownet config keys: colour"):
        FlowNetConfig.from_dict({"colour": 1})


def test_prediction_covers_every_row_and_rows_outside_the_region_follow_the_ego_motion():
    from sfl_core.flownet.infer import predict_flow
    from sfl_core.synthetic import simulate_pair

    pair = simulate_pair("tiny", seed=4).pair
    pc1 = pair.pc1.copy()
    pc1[:3] = np.nan
    torch.manual_seed(0)
    model = SceneFlowNet("tiny")
    pred = predict_flow(model, pc1, pair.pc2, n_points=256, ground1=pair.ground1, ground2=pair.ground2, seed=1)
    assert pred.flow.shape == pc1.shape and np.isnan(pred.flow[:3]).all()
    assert np.isfinite(pred.flow[3:]).all()
    region = np.isfinite(pc1).all(1) & ~pair.ground1 & (np.abs(pc1[:, :2]) < 35).all(1)
    np.testing.assert_array_equal(pred.predicted, region)
    rest = ~region & np.isfinite(pc1).all(1)
    p = pc1[rest].astype(np.float64)
    np.testing.assert_allclose(pred.flow[rest], p @ pred.ego_T[:3, :3].T + pred.ego_T[:3, 3] - p, atol=1e-5)
    again = predict_flow(model, pc1, pair.pc2, n_points=256, ground1=pair.ground1, ground2=pair.ground2, seed=1)
    np.testing.assert_array_equal(np.nan_to_num(again.flow), np.nan_to_num(pred.flow))
