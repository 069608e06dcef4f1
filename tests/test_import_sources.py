"""``sfl import`` on data the way users have it: multi-frame npz recordings, dataset roots, AV2 logs
reached by either route, copies of scans already imported, KITTI poses, parquet clouds, ``--key``,
the one preset rule, and the three flow kinds kept apart."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import app
from app.errors import InvalidArgument
from app.importer import import_source, plan_import
from app.pair_io import read_pair
from app.store import Store
from sfl_core.errors import SequenceError
from sfl_core.io import preset_for

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny():
    from sfl_core.synthetic import simulate_pair

    return [simulate_pair("tiny", seed=s).pair for s in (1, 2)]


def _frames_npz(path: Path, clouds, *, poses=None) -> Path:
    arrays = {}
    for k, pts in enumerate(clouds):
        arrays[f"xyz_{k}"] = pts.astype(np.float32)
        arrays[f"reflectivity_{k}"] = np.arange(len(pts), dtype=np.uint16)
    arrays["frame_id"] = np.arange(100, 100 + len(clouds))
    if poses is not None:
        arrays["poses_kitti_3x4"] = np.stack([P[:3, :].reshape(12) for P in poses])
    np.savez(path, **arrays)
    return path


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    P = np.eye(4)
    P[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    P[0, 3] = x
    return P


def _bin(path: Path, points: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.column_stack([points, np.zeros(len(points), np.float32)]).astype(np.float32).tofile(path)


def test_a_multi_frame_npz_imports_as_a_sequence_with_its_poses_and_labels_from_its_frames(tmp_path, tiny):
    clouds = [tiny[0].pc1, tiny[0].pc2, tiny[1].pc1]
    poses = [_pose(0.0), _pose(0.5, 1.0), _pose(1.0, 2.0)]
    rec = _frames_npz(tmp_path / "os1_frames.npz", clouds, poses=poses)
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, rec)  # auto: detected as frames-npz
        assert (r.format, r.pairs_added, r.frames_added) == ("frames-npz", 2, 3)
        rows = store.pairs.select()
        assert [p["name"] for p in rows] == ["os1_frames:xyz_0-xyz_1", "os1_frames:xyz_1-xyz_2"]
        assert {p["preset"] for p in rows} == {"kitti"}
        f = store.frames.get(rows[0]["frame2_id"])
        assert np.allclose(np.array(f["pose"]).reshape(4, 4), poses[1])
        # The registered pair reads back from its frames (the labeller's input), intensity included.
        pair = read_pair(store.pairs.source(rows[1]["id"]))
        assert np.array_equal(pair.pc1, clouds[1]) and np.array_equal(pair.pc2, clouds[2])
        assert pair.intensity1 is not None and pair.intensity1[5] == 5


def test_a_folder_of_recordings_of_different_sensors_never_pairs_across_files(tmp_path, tiny):
    d = tmp_path / "derived"
    d.mkdir()
    _frames_npz(d / "os1_frames.npz", [tiny[0].pc1, tiny[0].pc2])
    _frames_npz(d / "os0_frames.npz", [tiny[1].pc1[::4], tiny[1].pc2[::4], tiny[1].pc1[1::4]])
    with Store.create(tmp_path / "p") as store:
        with pytest.raises(SequenceError, match="multi-frame .npz.*--format frames-npz"):
            import_source(store, d, "folder")
        assert store.pairs.count() == 0
        r = import_source(store, d, "frames-npz")
        assert r.pairs_added == 3 and len(r.sources) == 2
        names = [p["name"] for p in store.pairs.select()]
        assert all(n.startswith(("os0_frames:", "os1_frames:")) and n.count("_frames") == 1 for n in names)
        assert import_source(store, d).pairs_kept == 3  # auto finds the same two sequences


def test_a_dataset_root_is_searched_and_each_source_imported_on_its_own(tmp_path, tiny):
    from sfl_core.io import save_pair

    root = tmp_path / "datasets"
    for n, pts in zip((0, 1, 2), (tiny[0].pc1, tiny[0].pc2, tiny[1].pc1)):
        _bin(root / "kitti" / "seq07" / "velodyne" / f"{n:06d}.bin", pts)
    (root / "examples" / "a" / "deep").mkdir(parents=True)
    save_pair(root / "examples" / "a" / "deep" / "one.npz", tiny[0])
    save_pair(root / "examples" / "two.npz", tiny[1])
    (root / ".hidden").mkdir()
    save_pair(root / ".hidden" / "x.npz", tiny[1])
    plan = plan_import(root, "auto")
    assert [(Path(p).relative_to(root).as_posix(), f) for p, f in plan] == [
        ("examples", "pairs"), ("examples/a/deep", "pairs"), ("kitti/seq07", "kitti")]
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, root, "pairs")  # pairs: searched below a folder holding no pair file
        assert r.pairs_added == 2 and [p["name"] for p in store.pairs.select()] == ["two", "one"]
        r = import_source(store, root)
        assert r.pairs_added == 2 and r.pairs_kept == 2 and len(r.sources) == 3
        assert [s["format"] for s in r.sources] == ["pairs", "pairs", "kitti"]
        (root / "empty" / "deeper").mkdir(parents=True)
        with pytest.raises(InvalidArgument, match="holds no sources"):
            import_source(store, root / "empty")


def _av2_log(root: Path, pair, *, labels: bool = True) -> Path:
    import pyarrow as pa
    import pyarrow.feather as feather

    lidar = root / "sensors" / "lidar"
    lidar.mkdir(parents=True)
    stamps = (315966265259836000, 315966265360032000, 315966265459836000)
    for ns, pts in zip(stamps, (pair.pc1, pair.pc2, pair.pc1[::3])):
        feather.write_feather(pa.table({c: pts[:, k].astype(np.float32) for k, c in enumerate("xyz")}), lidar / f"{ns}.feather")
    if labels:
        f = pair.flow.astype(np.float32)
        feather.write_feather(pa.table({"flow_tx_m": f[:, 0], "flow_ty_m": f[:, 1], "flow_tz_m": f[:, 2],
                                        "classes": np.zeros(len(f), np.uint8), "dynamic": np.zeros(len(f), bool)}),
                              root / "flow_labels.feather")
    return root


def test_an_av2_log_has_its_ground_truth_by_either_route_and_is_one_pair(tmp_path, tiny):
    log = _av2_log(tmp_path / "log", tiny[0])
    with Store.create(tmp_path / "p") as store:
        seq = import_source(store, log, "argoverse2")
        assert seq.pairs_added == 2 and any("ground truth of pair" in n for n in seq.notes)
        rows = store.pairs.select()
        assert [(p["flow_kind"], p["preset"]) for p in rows] == [("gt", "argoverse2"), ("none", "argoverse2")]
        pair = read_pair(store.pairs.source(rows[0]["id"]))
        assert pair.flow_kind == "gt" and np.allclose(pair.flow, tiny[0].flow, atol=1e-6)
        again = import_source(store, log, "pairs")  # the other route: the same two sweeps, the same pair
        assert (again.pairs_added, again.pairs_kept) == (0, 1) and store.pairs.count() == 2
        assert again.pair_ids == [rows[0]["id"]]


def test_a_sequence_imported_before_its_labels_existed_gains_them(tmp_path, tiny):
    log = _av2_log(tmp_path / "log", tiny[0], labels=False)
    with Store.create(tmp_path / "p") as store:
        import_source(store, log, "argoverse2")
        assert store.pairs.select()[0]["flow_kind"] == "none"
        _av2_log(tmp_path / "labels_only", tiny[0])
        shutil.copy(tmp_path / "labels_only" / "flow_labels.feather", log / "flow_labels.feather")
        import_source(store, log, "argoverse2")
        first = store.pairs.get(store.pairs.select()[0]["id"])
        assert (first["flow_kind"], first["pair_format"]) == ("gt", "av2-log")


def test_the_same_scans_under_another_path_are_skipped_with_a_note(tmp_path, tiny):
    from sfl_core.io import save_pair

    for n, pts in zip((0, 1), (tiny[0].pc1, tiny[0].pc2)):
        _bin(tmp_path / "seq" / "velodyne" / f"{n:06d}.bin", pts)
    (tmp_path / "pairs").mkdir()
    save_pair(tmp_path / "pairs" / "a.npz", tiny[1])
    shutil.copytree(tmp_path / "seq", tmp_path / "copy_of_seq")
    shutil.copytree(tmp_path / "pairs", tmp_path / "copy_of_pairs")
    with Store.create(tmp_path / "p") as store:
        import_source(store, tmp_path / "seq")
        import_source(store, tmp_path / "pairs")
        for copy in ("copy_of_seq", "copy_of_pairs"):
            r = import_source(store, tmp_path / copy)
            assert r.pairs_added == 0 and r.frames_added == 0 and store.pairs.count() == 2
            assert len(r.skipped) == 1 and "same scans (same checksums) are already pair" in r.skipped[0]["reason"]
        res = runner.invoke(app, ["import", str(tmp_path / "p"), str(tmp_path / "copy_of_seq")])
        assert res.exit_code == 0 and "already pair 1 000000-000001" in res.output, res.output


def test_kitti_poses_beside_the_scans_are_used_with_a_calibration_found_in_a_subfolder(tmp_path, tiny):
    seq = tmp_path / "kitti-00"
    for n, pts in zip((4, 5), (tiny[0].pc1, tiny[0].pc2)):
        _bin(seq / "velodyne" / f"{n:06d}.bin", pts)
    cam = [_pose(0.1 * k, 0.5 * k) for k in range(8)]  # T_world_cam0 per frame number
    (seq / "poses").mkdir()
    np.savetxt(seq / "poses" / "KITTI_00_gt.txt", np.stack([P[:3].reshape(12) for P in cam]))
    np.savetxt(seq / "poses" / "KITTI_00_gt_times.txt", 0.1 * np.arange(8))
    Tr = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1]], float)
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, seq, "kitti")
        assert any("no calibration" in n for n in r.notes) and store.frames.get(1)["pose"] is None
        (seq / "derived").mkdir()
        (seq / "derived" / "calib_seq00.txt").write_text("Tr: " + " ".join(f"{v:.6f}" for v in Tr[:3].reshape(12)) + "\n")
        r = import_source(store, seq, "kitti")
        assert any(n.startswith("poses from") and "calib_seq00.txt" in n for n in r.notes)
        P4, P5 = (np.array(store.frames.get(i)["pose"]).reshape(4, 4) for i in (1, 2))
        expect = np.linalg.inv(cam[5] @ Tr) @ cam[4] @ Tr  # source lidar -> target lidar
        assert np.allclose(np.linalg.inv(P5) @ P4, expect, atol=1e-6)
        assert store.frames.get(1)["timestamp"] == pytest.approx(0.4)


def test_parquet_point_clouds_import_with_the_timestamps_of_meta_json(tmp_path, tiny):
    import pyarrow as pa
    import pyarrow.parquet as pq

    d = tmp_path / "kitti_velodyne"
    d.mkdir()
    for k, pts in enumerate((tiny[0].pc1, tiny[0].pc2)):
        pq.write_table(pa.table({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "i": np.ones(len(pts), np.float32)}),
                       d / f"part.{k}.parquet")
    (d / "_metadata").write_bytes(b"dask")
    (d / "meta.json").write_text(json.dumps({"timestamps": ["2011-09-26 13:02:44.317412", "2011-09-26 13:02:44.420553"]}))
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, d)
        assert (r.format, r.pairs_added) == ("folder", 1) and store.pairs.select()[0]["preset"] == "kitti"
        t = [store.frames.get(i)["timestamp"] for i in (1, 2)]
        assert t[1] - t[0] == pytest.approx(0.103141, abs=1e-6)
        pair = read_pair(store.pairs.source(store.pairs.select()[0]["id"]))
        assert np.array_equal(pair.pc2, tiny[0].pc2)
    (d / "part.1.parquet").write_bytes(b"PAR1 broken")
    from sfl_core.errors import ScanFormatError
    from sfl_core.io import load_scan
    with pytest.raises(ScanFormatError, match="part.1.parquet.*Parquet"):
        load_scan(d / "part.1.parquet")


def test_key_picks_the_cloud_in_npz_scans_that_hold_several(tmp_path, tiny):
    d = tmp_path / "scans"
    d.mkdir()
    for k, (a, b) in enumerate(((tiny[0].pc1, tiny[1].pc1), (tiny[0].pc2, tiny[1].pc2))):
        np.savez(d / f"{k:04d}.npz", lidar_top=a, lidar_front=b)
    with Store.create(tmp_path / "p") as store:
        with pytest.raises(InvalidArgument, match="'lidar_rear' is not an array.*lidar_top"):
            import_source(store, d, "folder", key="lidar_rear")
        r = import_source(store, d, "folder", key="lidar_front")
        pair = read_pair(store.pairs.source(r.pair_ids[0]))
        assert np.array_equal(pair.pc1, tiny[1].pc1) and np.array_equal(pair.pc2, tiny[1].pc2)


def test_one_preset_rule_for_every_route():
    assert [preset_for(f) for f in ("kitti", "npy", "npz", "pcd", "ply", "xyz", "parquet", "frames-npz", "canonical",
                                    "kitti-egoflow-npz", "ddf-xyz", "3dsfl-folder", None)] == ["kitti"] * 13
    assert [preset_for(f) for f in ("argoverse2", "av2-log", "av2-pair-npz", "icpflow-npz")] == ["argoverse2"] * 4
    assert preset_for("nuscenes") == "nuscenes"
    from app.estimate import default_preset
    assert default_preset(source="x/000001.bin") == "kitti" and default_preset(source="x/1.feather") == "argoverse2"


def test_ground_truth_ego_only_and_pseudo_flow_are_three_figures(tmp_path, tiny):
    from dataclasses import replace

    from sfl_core.io import save_pair

    src = tmp_path / "pairs"
    src.mkdir()
    save_pair(src / "gt.npz", tiny[0])
    save_pair(src / "ego.npz", replace(tiny[1], flow_kind="ego-only", classes=None, dynamic=None))
    save_pair(src / "pseudo.npz", replace(tiny[0], pc1=tiny[0].pc1 + 0.001, flow_kind="pseudo", classes=None, dynamic=None))
    with Store.create(tmp_path / "p") as store:
        import_source(store, src)
        kinds = {p["name"]: p["flow_kind"] for p in store.pairs.select()}
        assert kinds == {"ego": "ego-only", "gt": "gt", "pseudo": "pseudo"}
        with store.write():
            for name, epe in (("gt", 0.1), ("ego", 0.5), ("pseudo", 0.9)):
                store.db.execute("UPDATE pairs SET epe3d = ? WHERE name = ?", [epe, name])
        s = store.summary()
        assert (s["with_gt"], s["with_ego"], s["with_pseudo"]) == (1, 1, 1)
        assert (s["mean_epe3d"], s["mean_ego_epe3d"], s["mean_pseudo_epe3d"]) == (0.1, 0.5, 0.9)
    res = runner.invoke(app, ["status", str(tmp_path / "p")])
    assert "mean EPE3D 0.100 m (ground truth; 1 scored of 1 pairs with it)" in res.output
    assert "mean ego EPE 0.500 m (against ego-motion-only flow, 1 scored of 1 pairs" in res.output
    res = runner.invoke(app, ["pairs", str(tmp_path / "p")])
    lines = {line.split()[1]: line.split() for line in res.output.splitlines()[1:-1]}
    assert lines["ego"][4] == "ego" and lines["gt"][4] == "gt" and lines["pseudo"][4] == "pseudo"
    assert "frames" not in res.output.splitlines()[0]
    assert "frames" in runner.invoke(app, ["pairs", str(tmp_path / "p"), "--wide"]).output.splitlines()[0]


def test_fit_metrics_name_the_flow_they_are_against(tiny):
    from dataclasses import replace

    from app.labelling import fit_metrics
    from sfl_core.labeller.fit import MotionFit

    class _Fit:  # just the flow fit_metrics reads
        flow = np.zeros_like(tiny[0].flow)

    assert fit_metrics(tiny[0], _Fit())["flow_kind"] == "gt"
    ego = replace(tiny[0], flow_kind="ego-only", classes=None, dynamic=None)
    m = fit_metrics(ego, _Fit())
    assert m["flow_kind"] == "ego-only" and "mdyn" not in m and m["epe3d"] > 0
    assert not ego.has_gt and tiny[0].has_gt
    assert MotionFit  # imported to show the real type is not needed here


@pytest.mark.realdata
def test_every_folder_of_the_shared_data_imports(tmp_path, shared_data):
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, shared_data)
        by = {Path(s["path"]).relative_to(shared_data).as_posix(): s for s in r.sources}
        assert by["ouster-sdk/derived/OS-1-128_v2.3.0_1024x10_lb_n3_frames.npz"]["pairs"] == 2
        assert by["ouster-sdk/derived/osf_fw_3.2_10scans_frames.npz"]["pairs"] == 9
        assert by["kitti-raw-0002"]["format"] == "folder" and by["kitti-raw-0002"]["pairs"] == 2
        assert by["kitti-odometry-00"]["format"] == "kitti"
        assert {k for k in by if k.startswith("3dsflabelling/")} == {
            "3dsflabelling/Argoverse_Scene_Flow_Example/315986786560354000",
            "3dsflabelling/lidarKITTI_Scene_Flow_Example/00_pair_0",
            "3dsflabelling/nuScenes_Scene_Flow_Example/n008-2018-08-30-15-31-50-0400__LIDAR_TOP__1535657659698499"}
        av2 = [p for p in store.pairs.select() if p["name"] == "315966265259836000-315966265360032000"]
        assert len(av2) == 1 and av2[0]["flow_kind"] == "gt" and av2[0]["preset"] == "argoverse2"
        kitti = {p["name"]: p for p in store.pairs.select() if p["name"].startswith("000094")}
        assert kitti["000094-000095"]["flow_kind"] == "none"
        f = store.frames.get(kitti["000094-000095"]["frame1_id"])
        assert f["pose"] is not None
        assert all(p["preset"] == "kitti" for p in store.pairs.select() if "Scene_Flow" in (p["name"] or "") or
                   p["name"] in ("00_pair_0", "315986786560354000"))


def test_inspect_reads_a_recording_as_a_sequence_and_one_array_by_key(tmp_path, tiny):
    rec = _frames_npz(tmp_path / "rec_frames.npz", [tiny[0].pc1, tiny[0].pc2], poses=[_pose(0), _pose(1)])
    res = runner.invoke(app, ["inspect", str(rec)])
    assert res.exit_code == 0 and "format frames-npz  frames 2  pairs 1  poses 2 of 2" in res.output, res.output
    res = runner.invoke(app, ["inspect", str(rec), "--key", "xyz_1"])
    assert res.exit_code == 0 and f"rows {len(tiny[0].pc2)}" in res.output
    res = runner.invoke(app, ["inspect", str(rec), "--key", "lidar"])
    assert res.exit_code == 2 and "rec_frames.npz" in res.output and "no array 'lidar'" in res.output


def test_nuscenes_sweeps_get_their_lidar_poses_from_the_tables_above(tmp_path, tiny):
    from scipy.spatial.transform import Rotation

    from sfl_core.io import load_sequence

    root = tmp_path / "nuscenes"
    sweeps = root / "sweeps" / "LIDAR_TOP"
    sweeps.mkdir(parents=True)
    names = [f"n008-2018-08-01-15-16-36-0400__LIDAR_TOP__15331516035{k}7590.pcd.bin" for k in (4, 5)]
    for name, pts in zip(names, (tiny[0].pc1, tiny[0].pc2)):
        np.column_stack([pts, np.zeros((len(pts), 2), np.float32)]).astype(np.float32).tofile(sweeps / name)
    assert "no nuScenes tables" in load_sequence(sweeps, format="nuscenes").notes[0]

    def quat(yaw_deg):
        x, y, z, w = Rotation.from_euler("z", yaw_deg, degrees=True).as_quat()
        return [w, x, y, z]

    tables = root / "v1.0-mini"
    tables.mkdir()
    ego = [{"token": f"e{k}", "translation": [10.0 + k, 2.0, 0.0], "rotation": quat(3.0 * k)} for k in (0, 1)]
    calib = [{"token": "c", "sensor_token": "s", "translation": [0.9, 0.0, 1.8], "rotation": quat(-90.0)}]
    data = [{"token": f"d{k}", "ego_pose_token": f"e{k}", "calibrated_sensor_token": "c",
             "filename": f"sweeps/LIDAR_TOP/{names[k]}"} for k in (0, 1)]
    data.append({"token": "cam", "ego_pose_token": "e0", "calibrated_sensor_token": "c",
                 "filename": "samples/CAM_FRONT/x.jpg"})
    for name, rows in (("ego_pose.json", ego), ("calibrated_sensor.json", calib), ("sample_data.json", data)):
        (tables / name).write_text(json.dumps(rows))
    seq = load_sequence(sweeps, format="nuscenes")
    assert "poses of 2 of 2 sweeps" in seq.notes[0]

    def T(rec):
        M = np.eye(4)
        w, x, y, z = rec["rotation"]
        M[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        M[:3, 3] = rec["translation"]
        return M

    for k in (0, 1):
        assert np.allclose(seq.frames[k].pose, T(ego[k]) @ T(calib[0]))
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, sweeps)
        assert r.format == "nuscenes" and store.pairs.select()[0]["preset"] == "nuscenes"
        assert store.frames.get(1)["pose"] is not None
    (tables / "ego_pose.json").write_text("{not json")
    from sfl_core.errors import ScanFormatError
    with pytest.raises(ScanFormatError, match="ego_pose.json"):
        load_sequence(sweeps, format="nuscenes")
