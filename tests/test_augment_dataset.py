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


@pytest.fixture(scope="module")
def export_folder(tmp_path_factory):
    """An ``sfl export`` (npz) of 2 accepted tiny pairs with oracle fits, 3 variants of 512 rows each."""
    from web_helpers import make_project

    from app.export import ExportOptions, export_project
    from app.store import Store

    base = tmp_path_factory.mktemp("dataset-export")
    root = make_project(base / "projects", n_pairs=2, labelled=2, noise=(0.0,))
    with Store.open(root) as store:
        store.reviews.add(store.pairs.ids(), "accept", reviewer="ana")
        report = export_project(store, base / "out", ExportOptions(variants=3, points=512, seed=7))
    assert (report.n_pairs, report.n_samples) == (2, 6)
    return base / "out"


def _npz(path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_an_export_in_exported_mode_serves_its_files_as_written(export_folder):
    files = sorted(export_folder.glob("*.npz"))
    ds = AugmentedFlowDataset.from_export(export_folder)
    assert ds.mode == "exported" and len(ds) == len(files) == 6 and list(ds.files) == files
    for i, path in enumerate(files):
        want, s = _npz(path), ds.sample(i)
        assert s["path"] == path
        for k in ("pc1", "pc2", "flow", "rows", "dynamic"):
            np.testing.assert_array_equal(s[k], want[k])
        pc1, pc2, flow = ds[i]
        assert torch.equal(pc1, torch.from_numpy(want["pc1"])) and torch.equal(pc2, torch.from_numpy(want["pc2"]))
        assert torch.equal(flow, torch.from_numpy(want["flow"]))
        # The item's source is the fit of its own pair, on the exported rows.
        np.testing.assert_array_equal(ds.source(i).points, want["pc1"])
        np.testing.assert_array_equal(ds.source(i).fit.point_box, want["point_box"])
    ds.set_epoch(3)
    assert torch.equal(ds[4][1], torch.from_numpy(_npz(files[4])["pc2"]))
    batch = next(iter(DataLoader(ds, batch_size=3)))
    assert [tuple(t.shape) for t in batch] == [(3, 512, 3)] * 3

    shuffled = AugmentedFlowDataset.from_export(export_folder, shuffle_pc2=True, seed=1)
    s, want = shuffled.sample(2), _npz(files[2])
    np.testing.assert_array_equal(s["pc1"], want["pc1"])
    np.testing.assert_array_equal(s["pc2"], want["pc2"][s["pc2_order"]])
    assert not np.array_equal(s["pc2_order"], np.arange(512))


def test_an_export_in_augment_mode_draws_fresh_labels_from_one_source_per_pair(export_folder):
    files = sorted(export_folder.glob("*.npz"))
    ds = AugmentedFlowDataset.from_export(export_folder, mode="augment", seed=3)
    assert ds.mode == "augment" and len(ds) == 6 and ds.n_points == 512
    assert len(ds.items) == 2 and ds.config.variants == 3
    assert ds.source(0) is ds.source(2) is ds.source(4) and ds.source(1) is not ds.source(0)
    by_pair = {int(_npz(f)["pair_id"]): _npz(f) for f in files}
    for f in files:  # every variant of a pair holds the same fit on the same rows
        variant, first = _npz(f), by_pair[int(_npz(f)["pair_id"])]
        for k in ("pc1", "rows", "point_box", "ego_T", "box_T"):
            np.testing.assert_array_equal(variant[k], first[k])
    for i in range(2):
        exported = by_pair[sorted(by_pair)[i]]
        s = ds.sample(i)
        # Rows of the pair's exported sample, moved by a fresh draw of the fit they share.
        np.testing.assert_array_equal(s["pc1"], exported["pc1"][s["rows"]])
        np.testing.assert_array_equal(s["flow"], s["pc2"] - s["pc1"])
        assert not any(np.array_equal(s["pc2"], _npz(f)["pc2"]) for f in files)
    first = ds[2][1].clone()
    assert torch.equal(AugmentedFlowDataset.from_export(export_folder, mode="augment", seed=3)[2][1], first)
    assert not torch.equal(ds[0][1], first)
    ds.set_epoch(1)
    assert not torch.equal(ds[2][1], first)
    ds.set_epoch(0)
    assert torch.equal(ds[2][1], first)

    longer = AugmentedFlowDataset.from_export(export_folder, mode="augment", n_points=128, length=10, config="none")
    assert len(longer) == 10 and longer[9][0].shape == (128, 3) and longer.config.name == "none"
    with pytest.raises(IndexError):
        longer[10]


def test_export_folders_that_cannot_be_read_raise_clear_errors(export_folder, tmp_path):
    import json
    import shutil

    from app.export import MANIFEST, MANIFEST_SCHEMA, MANIFEST_VERSION, ExportOptions, export_project
    from app.store import Store
    from sfl_core.augment.dataset import EXPORT_MANIFEST, EXPORT_SCHEMA, EXPORT_SCHEMA_VERSION

    assert (EXPORT_MANIFEST, EXPORT_SCHEMA, EXPORT_SCHEMA_VERSION) == (MANIFEST, MANIFEST_SCHEMA, MANIFEST_VERSION)

    def copy(name: str):
        out = tmp_path / name
        shutil.copytree(export_folder, out)
        return out, json.loads((out / "manifest.json").read_text())

    with pytest.raises(FileNotFoundError, match="no such export folder"):
        AugmentedFlowDataset.from_export(tmp_path / "nowhere")
    no_manifest, _ = copy("no-manifest")
    (no_manifest / "manifest.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"no-manifest/manifest\.json: no such file; .* not an sfl export"):
        AugmentedFlowDataset.from_export(no_manifest)
    no_sample, _ = copy("no-sample")
    victim = sorted(no_sample.glob("*.npz"))[4]
    victim.unlink()
    with pytest.raises(FileNotFoundError, match=f"{victim.name}: sample file listed in .*manifest.json is missing"):
        AugmentedFlowDataset.from_export(no_sample, mode="augment")
    for name, change, message in (
        ("schema", {"schema": "other"}, "not an sfl export manifest .schema 'other'"),
        ("version", {"schema_version": 2}, "export manifest version 2 is not supported .this sfl reads version 1"),
        ("count", {"samples": "drop-one"}, "lists 5 samples, expected 2 pairs x 3 variants"),
    ):
        folder, manifest = copy(name)
        if change.get("samples") == "drop-one":
            manifest["samples"] = manifest["samples"][:-1]
        else:
            manifest.update(change)
        (folder / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(ValueError, match=message):
            AugmentedFlowDataset.from_export(folder)
    bad_json, _ = copy("bad-json")
    (bad_json / "manifest.json").write_text("{")
    with pytest.raises(ValueError, match="bad-json/manifest.json: not a readable JSON manifest"):
        AugmentedFlowDataset.from_export(bad_json)

    project = next((export_folder.parent / "projects").iterdir())
    with Store.open(project) as store:
        export_project(store, tmp_path / "kitti", ExportOptions(format="kitti-sf", points=256))
    with pytest.raises(ValueError, match="written in format 'kitti-sf'; AugmentedFlowDataset reads 'npz' exports only"):
        AugmentedFlowDataset.from_export(tmp_path / "kitti")

    with pytest.raises(ValueError, match="mode must be 'exported' or 'augment'"):
        AugmentedFlowDataset.from_export(export_folder, mode="fresh")
    with pytest.raises(ValueError, match="n_points, length only apply to mode='augment'"):
        AugmentedFlowDataset.from_export(export_folder, n_points=128, length=4)
    with pytest.raises(ValueError, match="length must be a positive integer"):
        AugmentedFlowDataset.from_export(export_folder, mode="augment", length=0)
