"""``sfl export --format opensceneflow`` and ``--format av2``: every field against the npz export
of the same samples, read back the way the trainers and the official Argoverse 2 loader read them,
and regenerated bit for bit from the manifest."""

from __future__ import annotations

import json
import os
import pickle
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import app
from app.errors import ExportError
from app.export import OSF_INDEX_FILES, ExportOptions, export_from_manifest, export_project
from app.pair_io import file_checksum
from app.store import Store

h5py = pytest.importorskip("h5py")

OPTS = dict(variants=2, points=1024, seed=3)
DT_NS = 100_000_000  # the synthetic pairs are 0.1 s apart


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Two accepted pairs with oracle fits (movers included), exported as npz, opensceneflow and
    av2 with the same options; ``{"root", "npz", "opensceneflow", "av2", "pairs", "grounds"}``."""
    from web_helpers import make_project

    from app.pair_io import read_pair
    from app.store import PairSource

    base = tmp_path_factory.mktemp("formats")
    root = make_project(base / "projects", n_pairs=2, labelled=2, noise=(0.0,))
    out = {"root": root}
    with Store.open(root) as store:
        store.reviews.add(store.pairs.ids(), "accept", reviewer="ana")
        for fmt in ("npz", "opensceneflow", "av2"):
            report = export_project(store, base / fmt, ExportOptions(format=fmt, **OPTS))
            assert (report.n_pairs, report.n_samples, report.format) == (2, 4, fmt)
            out[fmt] = base / fmt
        out["pairs"], out["grounds"] = {}, {}
        for pid in store.pairs.ids():
            out["pairs"][pid] = read_pair(PairSource.from_dict(store.pairs.source(pid).to_dict()))
            with _ground(store, pid) as g:
                out["grounds"][pid] = g["ground1"]
    return out


def _ground(store: Store, pair_id: int):
    return np.load(store.project_file(store.fits.get(store.pairs.get(pair_id)["fit_id"])["ground_path"]))


def _npz_samples(folder: Path) -> dict[str, dict]:
    out = {}
    for path in sorted(folder.glob("*.npz")):
        with np.load(path) as z:
            out[path.stem] = {k: z[k] for k in z.files}
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# A test-only reader that does what OpenSceneFlow's loader does with a preprocessed folder:
# HDF5Dataset.__init__, valid_index and __getitem__ in src/dataset.py (KTH-RPL/OpenSceneFlow), for
# two frames and no self-supervised labels, and cal_pose0to1 in src/models/basic/__init__.py.
# OpenSceneFlow needs CUDA extensions and is not pip installable, so it is mirrored here.

OSF_OPTIONAL = ("ego_motion", "lidar_dt", "lidar_center", "flow", "flow_is_valid", "flow_category_indices",
                "flow_instance_id", "dufo")


class OpenSceneFlowReader:
    """``index_total.pkl`` lists ``[scene_id, key]``; frame ``i`` pairs with frame ``i + 1`` of
    the same scene, an index on a scene's last frame is clamped to the frame before; the scene
    bounds compare the keys as the loader does (as strings)."""

    def __init__(self, directory: Path, *, eval: bool = False, train: bool = False) -> None:
        self.directory = Path(directory)
        with open(self.directory / "index_total.pkl", "rb") as f:
            self.index = pickle.load(f)
        self.bounds: dict[str, dict] = {}
        for i, (scene, key) in enumerate(self.index):
            b = self.bounds.setdefault(scene, {"min_t": key, "max_t": key, "min_i": i, "max_i": i})
            if key < b["min_t"]:
                b["min_t"], b["min_i"] = key, i
            if key > b["max_t"]:
                b["max_t"], b["max_i"] = key, i
        self.eval_index = None
        if eval:  # no index_eval.pkl: the loader falls back to index_flow.pkl
            assert not (self.directory / "index_eval.pkl").exists()
            with open(self.directory / "index_flow.pkl", "rb") as f:
                self.eval_index = pickle.load(f)
        if train:  # training mode checks that the first scene's frames (all but its last) have flow
            scene = next(iter(self.bounds))
            with h5py.File(self.directory / f"{scene}.h5", "r") as f:
                for i in range(self.bounds[scene]["min_i"], self.bounds[scene]["max_i"]):
                    assert "flow" in f[str(self.index[i][1])], "training would switch to index_flow.pkl"

    def __len__(self) -> int:
        return len(self.eval_index) if self.eval_index is not None else len(self.index)

    def _position(self, i: int) -> int:
        if self.eval_index is not None:
            i = self.index.index(self.eval_index[i])  # list equality: entries must be lists
            assert i < self.bounds[self.index[i][0]]["max_i"]
            return i
        scene = self.index[i][0]
        return max(self.bounds[scene]["min_i"], min(self.bounds[scene]["max_i"] - 1, i))

    def __getitem__(self, i: int) -> dict:
        i = self._position(i)
        scene, key = self.index[i]
        out = {"scene_id": scene, "timestamp": key}
        with h5py.File(self.directory / f"{scene}.h5", "r") as f:
            g0, g1 = f[str(key)], f[str(self.index[i + 1][1])]
            assert self.index[i + 1][0] == scene
            out.update(pc0=g0["lidar"][:][:, :3], gm0=g0["ground_mask"][:], pose0=g0["pose"][:],
                       pc1=g1["lidar"][:][:, :3], gm1=g1["ground_mask"][:], pose1=g1["pose"][:])
            out.update({k: g0[k][:] for k in OSF_OPTIONAL if k in g0})
            if self.eval_index is not None:
                out["eval_mask"] = ~g0["ground_mask"][:] if "eval_mask" not in g0 else g0["eval_mask"][:]
        return out


def _pose0to1(pose0: np.ndarray, pose1: np.ndarray) -> np.ndarray:
    inv1 = np.eye(4)
    inv1[:3, :3] = pose1[:3, :3].T
    inv1[:3, 3] = -pose1[:3, :3].T @ pose1[:3, 3]
    return (inv1 @ pose0.astype(np.float64)).astype(np.float32)


def test_opensceneflow_scenes_hold_the_npz_samples_in_the_loaders_layout(exports):
    npz = _npz_samples(exports["npz"])
    out = exports["opensceneflow"]
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{s}.h5" for s in npz] + list(OSF_INDEX_FILES)
                                                           + ["manifest.json"])
    for stem, s in npz.items():
        pair = exports["pairs"][int(s["pair_id"])]
        with h5py.File(out / f"{stem}.h5", "r") as f:
            assert list(f.keys()) == ["0", str(DT_NS)]
            g0, g1 = f["0"], f[str(DT_NS)]
            S = len(s["pc1"])
            want = {"lidar": ((S, 3), np.float32), "ground_mask": ((S,), np.bool_), "pose": ((4, 4), np.float64),
                    "flow": ((S, 3), np.float32), "flow_is_valid": ((S,), np.bool_),
                    "flow_category_indices": ((S,), np.uint8), "flow_instance_id": ((S,), np.int16),
                    "ego_motion": ((4, 4), np.float32), "dynamic": ((S,), np.bool_), "rows": ((S,), np.int64)}
            assert {k: (g0[k].shape, g0[k].dtype) for k in g0} == want
            assert {k: (g1[k].shape, g1[k].dtype) for k in g1} == {k: want[k] for k in ("lidar", "ground_mask", "pose")}
            np.testing.assert_array_equal(g0["lidar"][:], s["pc1"])
            np.testing.assert_array_equal(g1["lidar"][:], s["pc2"])
            np.testing.assert_array_equal(g0["flow"][:], s["flow"])
            np.testing.assert_array_equal(g1["lidar"][:] - g0["lidar"][:], g0["flow"][:])  # flow == pc2 - pc1
            np.testing.assert_array_equal(g0["rows"][:], s["rows"])
            np.testing.assert_array_equal(g0["dynamic"][:], s["dynamic"])
            np.testing.assert_array_equal(g0["flow_instance_id"][:], s["box"] + 1)
            assert (g0["flow_instance_id"][:] > 0).any()  # the oracle fits move some rows
            ground = exports["grounds"][int(s["pair_id"])][s["rows"]]
            np.testing.assert_array_equal(g0["ground_mask"][:], ground)
            np.testing.assert_array_equal(g1["ground_mask"][:], ground)
            assert not ground.any()  # the rows are drawn from the non-ground region
            assert g0["flow_is_valid"][:].all()
            np.testing.assert_array_equal(g0["flow_category_indices"][:], pair.classes[s["rows"]] + 1)
            assert set(np.unique(g0["flow_category_indices"][:])) > {0}  # background and objects
            np.testing.assert_array_equal(g0["ego_motion"][:], s["label_ego_T"].astype(np.float32))
            np.testing.assert_array_equal(g0["pose"][:], np.eye(4))
            np.testing.assert_allclose(g1["pose"][:] @ s["label_ego_T"], np.eye(4), atol=1e-12)
            for k in ("pair_id", "fit_id", "label_set_id", "seed", "variant"):
                assert f.attrs[k] == s[k] and f.attrs[k].dtype == np.int64
            assert f.attrs["threshold"] == s["threshold"]
            # Static rows follow the ego motion: the trainers subtract exactly this flow.
            static = ~s["dynamic"]
            moved = s["pc1"][static].astype(np.float64) @ s["label_ego_T"][:3, :3].T + s["label_ego_T"][:3, 3]
            np.testing.assert_allclose(s["pc1"][static] + s["flow"][static], moved, atol=1e-4)

    with open(out / "index_total.pkl", "rb") as f:
        total = pickle.load(f)
    with open(out / "index_flow.pkl", "rb") as f:
        flow = pickle.load(f)
    assert total == [[stem, key] for stem in npz for key in ("0", str(DT_NS))]
    assert flow == [[stem, "0"] for stem in npz]

    reader = OpenSceneFlowReader(out, train=True)
    assert len(reader) == 2 * len(npz)
    for i in range(len(reader)):
        item = reader[i]
        s = npz[item["scene_id"]]
        assert item["timestamp"] == "0"  # both frames of a scene give its one source frame
        assert set(item) == {"scene_id", "timestamp", "pc0", "gm0", "pose0", "pc1", "gm1", "pose1", "ego_motion",
                             "flow", "flow_is_valid", "flow_category_indices", "flow_instance_id"}
        np.testing.assert_array_equal(item["pc0"], s["pc1"])
        np.testing.assert_array_equal(item["pc1"], s["pc2"])
        np.testing.assert_array_equal(item["flow"], s["flow"])
        for k in ("flow", "flow_is_valid", "flow_category_indices", "flow_instance_id"):
            assert len(item[k]) == len(item["pc0"][~item["gm0"]])  # the collate masks them with gm0
        np.testing.assert_allclose(_pose0to1(item["pose0"], item["pose1"]), item["ego_motion"], atol=1e-6)
    evaluator = OpenSceneFlowReader(out, eval=True)
    assert len(evaluator) == len(npz)
    for i in range(len(evaluator)):
        item = evaluator[i]
        assert item["eval_mask"].all() and item["eval_mask"].dtype == np.bool_

    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["index_files"] == [{"file": n, "sha256": file_checksum(out / n)} for n in OSF_INDEX_FILES]
    assert manifest["software"]["h5py"] == h5py.__version__ and manifest["software"]["hdf5"]
    sample = manifest["samples"][1]
    assert sample["files"] == [f"{sorted(npz)[1]}.h5"] and sample["timestamps_ns"] == [0, DT_NS]
    assert sample["sha256"] == [file_checksum(out / sample["files"][0])]


def _read_feather(path: Path) -> dict[str, np.ndarray]:
    import pyarrow.feather as feather

    table = feather.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}


def test_av2_logs_hold_the_npz_samples_in_the_argoverse2_layout(exports):
    from scipy.spatial.transform import Rotation

    npz = _npz_samples(exports["npz"])
    out = exports["av2"]
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "train", "train_sceneflow_feather"]
    assert sorted(p.name for p in (out / "train").iterdir()) == sorted(npz)
    for stem, s in npz.items():
        log = out / "train" / stem
        assert sorted(str(p.relative_to(log)) for p in log.rglob("*") if p.is_file()) == sorted([
            "city_SE3_egovehicle.feather", f"map/{stem}___img_Sim2_city.json",
            f"map/{stem}_ground_height_surface____sfl.npy", "sensors/lidar/0.feather",
            f"sensors/lidar/{DT_NS}.feather"])
        for name, pts in (("0", s["pc1"]), (str(DT_NS), s["pc2"])):
            sweep = _read_feather(log / "sensors" / "lidar" / f"{name}.feather")
            assert list(sweep) == ["x", "y", "z"] and all(v.dtype == np.float32 for v in sweep.values())
            np.testing.assert_array_equal(np.stack([sweep["x"], sweep["y"], sweep["z"]], axis=1), pts)
        poses = _read_feather(log / "city_SE3_egovehicle.feather")
        assert list(poses) == ["timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"]
        np.testing.assert_array_equal(poses["timestamp_ns"], np.array([0, DT_NS], np.int64))
        T = np.tile(np.eye(4), (2, 1, 1))
        T[:, :3, :3] = Rotation.from_quat(np.stack([poses[k] for k in ("qx", "qy", "qz", "qw")], axis=1)).as_matrix()
        T[:, :3, 3] = np.stack([poses[k] for k in ("tx_m", "ty_m", "tz_m")], axis=1)
        np.testing.assert_allclose(T[0], np.eye(4), atol=1e-15)
        np.testing.assert_allclose(T[1] @ s["label_ego_T"], np.eye(4), atol=1e-12)

        flow = _read_feather(out / "train_sceneflow_feather" / stem / "0.feather")
        assert sorted(p.name for p in (out / "train_sceneflow_feather" / stem).iterdir()) == ["0.feather"]
        assert {k: v.dtype for k, v in flow.items()} == {
            "flow_tx_m": np.float32, "flow_ty_m": np.float32, "flow_tz_m": np.float32, "is_valid": np.bool_,
            "classes_0": np.int8, "is_dynamic": np.bool_, "is_ground_0": np.bool_}
        np.testing.assert_array_equal(np.stack([flow["flow_tx_m"], flow["flow_ty_m"], flow["flow_tz_m"]], 1), s["flow"])
        assert flow["is_valid"].all()
        np.testing.assert_array_equal(flow["is_dynamic"], s["dynamic"])
        np.testing.assert_array_equal(flow["is_ground_0"], exports["grounds"][int(s["pair_id"])][s["rows"]])
        np.testing.assert_array_equal(flow["classes_0"], exports["pairs"][int(s["pair_id"])].classes[s["rows"]])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["software"]["pyarrow"] and "index_files" not in manifest
    sample = manifest["samples"][0]
    assert len(sample["files"]) == 6 and sample["sha256"] == [file_checksum(out / f) for f in sample["files"]]
    assert sample["timestamps_ns"] == [0, DT_NS] and sample["log_id"] == sorted(npz)[0]


def test_the_official_argoverse2_loader_reads_the_av2_export(exports, tmp_path):
    """bucketed-scene-flow-eval's own Argoverse 2 scene flow loader (the one ZeroFlow and
    SceneFlowZoo train with): flow, validity, classes, ground and poses come back as exported."""
    av2 = pytest.importorskip("bucketed_scene_flow_eval.datasets.argoverse2",
                              reason="the official loader (bucketed-scene-flow-eval) is not installed")
    npz = _npz_samples(exports["npz"])
    loader = av2.ArgoverseSceneFlowSequenceLoader(exports["av2"] / "train")
    assert loader.get_sequence_ids() == sorted(npz)
    for stem, s in npz.items():
        seq = loader.load_sequence(stem)
        assert len(seq) == 2
        frame, meta = seq.load(0, 0)
        np.testing.assert_array_equal(frame.pc.full_pc.points, s["pc1"])
        np.testing.assert_array_equal(frame.flow.full_flow, s["flow"])
        assert frame.flow.mask.all()
        np.testing.assert_array_equal(frame.pc.full_pc_classes, exports["pairs"][int(s["pair_id"])].classes[s["rows"]])
        assert not meta.is_ground_points.any()  # the NaN height map: no map ground, as exported
        np.testing.assert_allclose(frame.pc.pose.ego_to_global.transform_matrix, np.eye(4), atol=1e-15)
        target, _ = seq.load(1, 0, with_flow=False)
        np.testing.assert_array_equal(target.pc.full_pc.points, s["pc2"])
        ego_T = np.linalg.inv(target.pc.pose.ego_to_global.transform_matrix)  # T_target_source
        np.testing.assert_allclose(ego_T, s["label_ego_T"], atol=1e-9)
        assert target.log_timestamp - frame.log_timestamp == DT_NS
    # The dataset class on top of it, as the trainers build it: one two-frame subsequence per sample.
    dataset = av2.Argoverse2CausalSceneFlow(root_dir=exports["av2"] / "train", subsequence_length=2,
                                            cache_root=tmp_path, use_cache=False)
    assert len(dataset) == len(npz)
    for k in range(len(dataset)):
        source, target = dataset[k]
        s = npz[source.log_id]
        np.testing.assert_array_equal(source.pc.full_pc.points, s["pc1"])
        np.testing.assert_array_equal(source.flow.full_flow, s["flow"])
        np.testing.assert_array_equal(target.pc.full_pc.points, s["pc2"])


def test_the_new_formats_regenerate_bit_for_bit_from_their_manifest(exports, tmp_path):
    with Store.open(exports["root"]) as store:
        for fmt in ("opensceneflow", "av2"):
            a = _files(exports[fmt])
            time.sleep(1.1)  # HDF5 would stamp modification times in seconds
            export_project(store, tmp_path / f"{fmt}-again", ExportOptions(format=fmt, **OPTS))
            assert _files(tmp_path / f"{fmt}-again") == a
            report = export_from_manifest(exports[fmt] / "manifest.json", tmp_path / f"{fmt}-regen")
            assert report.format == fmt and report.n_samples == 4
            assert _files(tmp_path / f"{fmt}-regen") == a
        other = export_project(store, tmp_path / "seed4", ExportOptions(format="opensceneflow", **dict(OPTS, seed=4)))
        assert other.n_samples == 4
        assert _files(tmp_path / "seed4")["000001_000.h5"] != _files(exports["opensceneflow"])["000001_000.h5"]
        # Without augmentation the ego motion is the fit's own.
        export_project(store, tmp_path / "plain", ExportOptions(format="opensceneflow", augment="none", points=256))
        export_project(store, tmp_path / "plain-npz", ExportOptions(augment="none", points=256))
        with h5py.File(tmp_path / "plain" / "000002_000.h5", "r") as f, \
                np.load(tmp_path / "plain-npz" / "000002_000.npz") as z:
            np.testing.assert_array_equal(f["0"]["ego_motion"][:], z["ego_T"].astype(np.float32))
            np.testing.assert_array_equal(f["0"]["flow"][:], z["flow"])
    res = CliRunner().invoke(app, ["export", str(exports["root"]), str(tmp_path / "cli"), "--format", "av2",
                                   "--points", "256", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["format"] == "av2" and (tmp_path / "cli" / "train_sceneflow_feather").is_dir()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_class_ids_outside_the_argoverse2_table_are_refused_with_a_sentence():
    from types import SimpleNamespace

    from app.export import _sample_classes

    rows = np.array([0, 1, 2])
    ok = _sample_classes(SimpleNamespace(classes=np.array([-1, 18, 29, 7], np.int32)), rows, 5)
    assert ok.dtype == np.int32 and ok.tolist() == [-1, 18, 29]
    assert _sample_classes(SimpleNamespace(classes=None), rows, 5).tolist() == [-1, -1, -1]
    with pytest.raises(ExportError, match=r"pair 5 has class ids 40 outside the Argoverse 2 categories \(-1\.\.29\)"):
        _sample_classes(SimpleNamespace(classes=np.array([3, 40, -1], np.int32)), rows, 5)


def test_an_unknown_format_in_a_manifest_is_refused(exports, tmp_path):
    from app.errors import InvalidArgument

    manifest = json.loads((exports["npz"] / "manifest.json").read_text())
    manifest["options"]["format"] = "parquet"
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(manifest))
    with pytest.raises(InvalidArgument, match="unknown export format 'parquet'"):
        export_from_manifest(path, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not any(n.startswith(".out") for n in os.listdir(tmp_path))


@pytest.mark.parametrize("fmt", ["opensceneflow", "av2"])
def test_a_full_disk_during_a_new_format_export_says_disk_full(exports, small_disk, fmt):
    tiny_disk = small_disk(256)
    with Store.open(exports["root"]) as store:
        with pytest.raises(ExportError, match="disk full while writing the export"):
            export_project(store, tiny_disk / fmt, ExportOptions(format=fmt, points=8192, variants=3))
    assert list(tiny_disk.iterdir()) == []  # the partial folder is gone
