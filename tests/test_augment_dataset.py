"""Tests for sfl_core.augment.dataset: freshly augmented (pc1, pc2, flow) training samples."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from torch.utils.data import DataLoader

from sfl_core.augment import AUGMENT_PRESETS
from sfl_core.augment.dataset import AugmentedFlowDataset, LabelSource, from_fit, read_label_export
from sfl_core.errors import ScanFormatError
from sfl_core.io import save_pair
from sfl_core.labeller.fit import MotionFit, save_fit
from sfl_core.synthetic import simulate_pair
from test_augment import fit_from_truth


def truth_fit(sp, nan_rows=()) -> tuple[np.ndarray, MotionFit]:
    """Source rows (``nan_rows`` made non-finite) and the exact fit of a synthetic pair's truth."""
    return fit_from_truth(sp, nan_rows=nan_rows)


@pytest.fixture(scope="module")
def synth():
    sp = simulate_pair("tiny", seed=3)
    pc1, fit = truth_fit(sp, nan_rows=(0, 1, 2))
    return pc1, sp.pair.ground1.copy(), fit, sp


def source_rows(pc1: np.ndarray, sample_pc1: np.ndarray) -> np.ndarray:
    """Row of the source each sampled point is (exact coordinate match)."""
    finite = np.flatnonzero(np.isfinite(pc1).all(axis=1))
    d, i = cKDTree(pc1[finite]).query(sample_pc1, k=1)
    assert np.all(d == 0), "every sampled pc1 point must be a source row"
    return finite[i]


def test_samples_keep_pc1_and_flow_aligned_after_sampling_and_shuffling(synth):
    pc1, ground, fit, _ = synth
    ds = AugmentedFlowDataset([(fit, pc1, ground)], "none", n_points=1024, shuffle_pc2=True, seed=1, repeats=3)
    s = ds.sample(0)
    rows = source_rows(pc1, s["pc1"])
    np.testing.assert_array_equal(rows, s["rows"])
    assert not ground[rows].any() and np.isfinite(s["pc1"]).all()
    assert len(np.unique(rows)) == 1024
    np.testing.assert_allclose(s["flow"], fit.flow[rows], atol=5e-5)
    target = s["pc1"] + s["flow"]
    # pc2 is a permutation of the targets, not row-aligned with pc1 any more.
    np.testing.assert_allclose(s["pc2"], s["label"].pc2[s["pc2_order"]])
    assert not np.allclose(s["pc2"], target, atol=1e-3)
    np.testing.assert_allclose(np.sort(s["pc2"], axis=0), np.sort(target, axis=0), atol=5e-5)
    pc1_t, pc2_t, flow_t = ds[0]
    assert pc1_t.dtype == torch.float32 and pc1_t.shape == (1024, 3)
    assert torch.equal(flow_t, torch.from_numpy(s["flow"])) and torch.equal(pc2_t, torch.from_numpy(s["pc2"]))


def test_without_shuffle_pc2_is_pc1_plus_flow_row_by_row(synth):
    pc1, ground, fit, _ = synth
    ds = AugmentedFlowDataset([(fit, pc1, ground)], "paper", n_points=512, seed=2, repeats=2)
    pc1_t, pc2_t, flow_t = ds[1]
    assert torch.equal(flow_t, pc2_t - pc1_t)


def test_fewer_rows_than_asked_are_sampled_with_replacement(synth):
    pc1, ground, fit, _ = synth
    usable = np.isfinite(pc1).all(axis=1) & ~ground
    n = int(usable.sum())
    ds = AugmentedFlowDataset([(fit, pc1, ground)], "paper", n_points=n + 500, seed=0, repeats=1)
    s = ds.sample(0)
    assert s["pc1"].shape == (n + 500, 3)
    assert set(np.unique(s["rows"])) == set(np.flatnonzero(usable))


def test_draws_depend_only_on_seed_epoch_and_index(synth):
    pc1, ground, fit, _ = synth
    make = lambda: AugmentedFlowDataset([(fit, pc1, ground)], "paper", n_points=256, seed=5, repeats=4)  # noqa: E731
    a, b = make(), make()
    assert torch.equal(a[2][1], b[2][1])
    assert not torch.equal(a[2][1], a[3][1])
    first = a[2][1].clone()
    a.set_epoch(1)
    assert not torch.equal(a[2][1], first)
    a.set_epoch(0)
    assert torch.equal(a[2][1], first)
    fresh = AugmentedFlowDataset([(fit, pc1, ground)], "paper", n_points=256, seed=None, repeats=1)
    assert not torch.equal(fresh[0][0], fresh[0][0])


def test_dataloader_batches_are_the_same_with_worker_processes(synth):
    pc1, ground, fit, _ = synth
    ds = AugmentedFlowDataset([(fit, pc1, ground)], "paper", n_points=128, seed=3, repeats=4)
    serial = list(DataLoader(ds, batch_size=2))
    parallel = list(DataLoader(ds, batch_size=2, num_workers=2))
    assert serial[0][0].shape == (2, 128, 3)
    for x, y in zip(serial, parallel):
        assert all(torch.equal(u, v) for u, v in zip(x, y))


def test_sources_from_saved_fit_and_pair_files(synth, tmp_path):
    sp = synth[3]
    pair_path = save_pair(tmp_path / "pair.npz", sp.pair)
    fit_path = save_fit(tmp_path / "fit.npz", truth_fit(sp)[1])
    ds = AugmentedFlowDataset([(str(fit_path), str(pair_path))], "none", n_points=300, seed=0, repeats=1)
    s = ds.sample(0)
    assert not sp.pair.ground1[s["rows"]].any()
    np.testing.assert_allclose(s["flow"], sp.pair.flow[s["rows"]], atol=5e-5)


def write_export(path, pc1, fit, ground=None, **extra):
    arrays = dict(pc1=pc1, ego_T=fit.ego_T, boxes=fit.boxes, box_T=fit.box_T, motion_prob=fit.motion_prob,
                  point_box=fit.point_box)
    if ground is not None:
        arrays["ground"] = ground
    arrays.update(extra)
    np.savez(path, **arrays)
    return path


def test_exported_label_set_sample_is_a_source(synth, tmp_path):
    pc1, ground, fit, _ = synth
    path = write_export(tmp_path / "sample.npz", pc1, fit, ground)
    src = read_label_export(path)
    np.testing.assert_allclose(src.fit.flow, fit.flow, atol=5e-5, equal_nan=True)
    np.testing.assert_array_equal(src.usable, np.isfinite(pc1).all(axis=1) & ~ground)
    ds = AugmentedFlowDataset([path, (fit, pc1, ground)], "paper", n_points=200, seed=4, repeats=1)
    a, b = ds.sample(0), ds.sample(1)
    assert a["pc1"].shape == b["pc1"].shape == (200, 3)
    assert np.array_equal(a["flow"], a["label"].pc2 - a["pc1"])


def test_bad_sources_raise_clear_errors(synth, tmp_path):
    pc1, ground, fit, _ = synth
    bad = tmp_path / "bad.npz"
    np.savez(bad, pc1=pc1, ego_T=fit.ego_T)
    with pytest.raises(ScanFormatError, match="missing boxes"):
        read_label_export(bad)
    wrong = write_export(tmp_path / "wrong.npz", pc1, fit, point_box=fit.point_box[:-1])
    with pytest.raises(ScanFormatError, match="point_box must be"):
        read_label_export(wrong)
    with pytest.raises(FileNotFoundError):
        read_label_export(tmp_path / "none.npz")
    with pytest.raises(ValueError, match="label source"):
        AugmentedFlowDataset([42], "paper")[0]
    with pytest.raises(ValueError, match="at least one source"):
        AugmentedFlowDataset([], "paper")
    with pytest.raises(ValueError, match="n_points"):
        AugmentedFlowDataset([(fit, pc1)], "paper", n_points=0)
    all_ground = np.ones(len(pc1), bool)
    with pytest.raises(ValueError, match="no usable rows"):
        AugmentedFlowDataset([from_fit(fit, pc1, all_ground)], "paper")[0]
    with pytest.raises(ValueError, match="usable must be"):
        LabelSource(fit, pc1, np.zeros(len(pc1) - 1, bool), "short")
    with pytest.raises(IndexError):
        AugmentedFlowDataset([(fit, pc1)], AUGMENT_PRESETS["paper"], repeats=2)[2]
    with pytest.raises(ValueError, match="source 'flat': points must have shape"):
        from_fit(fit, pc1[:, :2], name="flat")
    assert from_fit(fit, pc1.astype(np.float64)).points.dtype == np.float32
