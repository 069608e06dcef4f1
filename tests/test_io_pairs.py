"""The canonical pair file and the pair adapters (sfl_core.io.pairs)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from sfl_core.errors import ScanFormatError
from sfl_core.frames import R_CAMERA_LIDAR, apply_transform, camera_to_lidar, lidar_to_camera
from sfl_core.io.pairs import (
    SCHEMA_VERSION,
    av2_sweep_after,
    detect_pair_format,
    load_pair,
    load_pair_from_scans,
    load_peer_flow,
    save_pair,
)
from sfl_core.types import ScanPair

FIELDS = ("pc1", "pc2", "valid1", "valid2", "flow", "ground1", "ground2", "dynamic", "classes",
          "instances", "ego_T", "intensity1", "intensity2", "time1", "time2")


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def median_nn(a: np.ndarray, b: np.ndarray) -> float:
    a = a[np.isfinite(a).all(axis=1)]
    b = b[np.isfinite(b).all(axis=1)]
    return float(np.median(cKDTree(b).query(a, workers=-1)[0]))


def full_pair(n: int = 40, m: int = 37, seed: int = 0) -> ScanPair:
    rng = np.random.default_rng(seed)
    pc1 = rng.normal(size=(n, 3)).astype(np.float32)
    pc1[3] = np.nan
    return ScanPair(
        pc1=pc1, pc2=rng.normal(size=(m, 3)).astype(np.float32),
        flow=rng.normal(size=(n, 3)).astype(np.float32) * 0.1,
        ground1=rng.random(n) < 0.3, ground2=rng.random(m) < 0.3, dynamic=rng.random(n) < 0.1,
        classes=rng.integers(-1, 5, n).astype(np.int32), instances=rng.integers(-1, 3, n).astype(np.int32),
        ego_T=rigid([0, 0, 0.1], [0.5, 0.0, 0.01]), flow_kind="gt", name="pair-a",
        source=("a.bin", "b.bin"), intensity1=rng.random(n).astype(np.float32),
        intensity2=rng.random(m).astype(np.float32), timestamps=(1.0000000001, 1.1), notes=("note one",),
        time1=rng.uniform(0, 0.1, n).astype(np.float32), time2=rng.uniform(0, 0.1, m).astype(np.float32),
    )


def test_canonical_round_trip_is_exact(tmp_path: Path) -> None:
    pair = full_pair()
    out = save_pair(tmp_path / "p", pair)
    assert out.name == "p.npz" and detect_pair_format(out) == "canonical"
    back = load_pair(out)
    for k in FIELDS:
        a, b = getattr(pair, k), getattr(back, k)
        assert a.dtype == b.dtype, k
        np.testing.assert_array_equal(a, b, err_msg=k)
    assert back.valid1[3] == np.False_ and back.valid1.sum() == 39
    for k in ("flow_kind", "frame", "name", "source", "timestamps", "notes"):
        assert getattr(back, k) == getattr(pair, k), k
    with np.load(out, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
    assert meta["version"] == SCHEMA_VERSION and meta["schema"] == "sfl-pair"


def test_canonical_minimal_pair_has_no_optional_arrays(tmp_path: Path) -> None:
    pair = ScanPair(pc1=np.zeros((5, 3), np.float32), pc2=np.ones((4, 3), np.float32))
    out = save_pair(tmp_path / "min.npz", pair, compress=True)
    with np.load(out) as z:
        assert set(z.files) == {"pc1", "pc2", "valid1", "valid2", "meta"}
    back = load_pair(out)
    assert back.flow is None and back.flow_kind == "none" and back.ego_T is None and back.timestamps is None


def test_canonical_camera_frame_file_is_converted(tmp_path: Path) -> None:
    lidar = full_pair()
    cam = ScanPair(pc1=lidar_to_camera(lidar.pc1), pc2=lidar_to_camera(lidar.pc2),
                   flow=lidar_to_camera(lidar.flow), flow_kind="gt", frame="camera")
    back = load_pair(save_pair(tmp_path / "cam.npz", cam))
    assert back.frame == "lidar" and any("camera frame" in n for n in back.notes)
    np.testing.assert_allclose(back.pc1, lidar.pc1, atol=1e-6)
    np.testing.assert_allclose(back.flow, lidar.flow, atol=1e-6)


def test_canonical_newer_schema_is_refused(tmp_path: Path) -> None:
    out = save_pair(tmp_path / "p.npz", full_pair())
    with np.load(out) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["version"] = 99
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(out, **arrays)
    with pytest.raises(ScanFormatError, match="version 99"):
        load_pair(out)


def test_generic_npz_without_meta(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    pc1 = rng.normal(size=(30, 4)).astype(np.float64)
    f = tmp_path / "generic.npz"
    np.savez(f, pc1=pc1, pc2=rng.normal(size=(25, 3)), flow=np.zeros((30, 3)),
             ground1=(rng.random(30) > 0.5).astype(np.float32), classes=np.arange(30.0), extra=np.zeros(2))
    assert detect_pair_format(f) == "canonical"
    pair = load_pair(f)
    assert pair.flow_kind == "gt" and pair.pc1.dtype == np.float32
    np.testing.assert_array_equal(pair.intensity1, pc1[:, 3].astype(np.float32))
    assert pair.ground1.dtype == bool and pair.classes.dtype == np.int32
    assert any("extra" in n for n in pair.notes)
    np.savez(f, pc1=pc1, pc2=pc1, flow=np.zeros((29, 3)))
    with pytest.raises(ScanFormatError, match="flow has 29 rows") as err:
        load_pair(f)
    assert str(f) in str(err.value)
    np.savez(f, pc1=pc1, pc2=pc1, dynamic=np.zeros(31, bool))
    with pytest.raises(ScanFormatError, match="dynamic"):
        load_pair(f)


def test_unknown_inputs_name_the_path(tmp_path: Path) -> None:
    f = tmp_path / "x.npz"
    np.savez(f, points=np.zeros((3, 3)))
    with pytest.raises(ScanFormatError, match="pc1 and pc2") as err:
        load_pair(f)
    assert str(f) in str(err.value)
    d = tmp_path / "folder"
    d.mkdir()
    with pytest.raises(ScanFormatError, match="not a known pair folder"):
        load_pair(d)
    t = tmp_path / "a.txt"
    t.write_text("1 2 3\n")
    with pytest.raises(ScanFormatError, match="not a pair file"):
        load_pair(t)
    with pytest.raises(ValueError, match="unknown pair format"):
        load_pair(f, format="nope")


def write_feather(path: Path, **columns) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table(columns), path)


def make_av2_log(root: Path, counts=(30, 28, 26), labelled: int = 30, ego_npz: bool = False) -> dict:
    rng = np.random.default_rng(3)
    stamps = [315966265259836000 + k * 100_000_000 for k in range(len(counts))]
    for ns, c in zip(stamps, counts):
        xyz = (rng.normal(size=(c, 3)) * 5).astype(np.float16)
        write_feather(root / "sensors" / "lidar" / f"{ns}.feather", x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2],
                      intensity=rng.integers(0, 255, c).astype(np.uint8))
    flow = rng.normal(size=(labelled, 3)).astype(np.float32)
    classes = np.array([0, 3, 0, 19] * 8, dtype=np.uint8)[:labelled]
    write_feather(root / "flow_labels.feather", flow_tx_m=flow[:, 0], flow_ty_m=flow[:, 1], flow_tz_m=flow[:, 2],
                  classes=classes, dynamic=np.arange(labelled) % 5 == 0, is_ground_0=np.arange(labelled) % 2 == 0)
    T = [rigid([0, 0, 0.0], [10.0, 0, 0]), rigid([0, 0, 0.02], [11.0, 0.1, 0])]
    q = np.array([Rotation.from_matrix(P[:3, :3]).as_quat() for P in T])
    write_feather(root / "city_SE3_egovehicle.feather", timestamp_ns=np.array(stamps[:2], np.int64),
                  qw=q[:, 3], qx=q[:, 0], qy=q[:, 1], qz=q[:, 2],
                  tx_m=np.array([P[0, 3] for P in T]), ty_m=np.array([P[1, 3] for P in T]), tz_m=np.zeros(2))
    ego = np.linalg.inv(T[1]) @ T[0]
    if ego_npz:
        np.savez(root / "ego_motion.npz", ego_motion=ego[None].astype(np.float32))
    return {"flow": flow, "classes": classes, "ego": ego, "stamps": stamps}


def test_av2_log_adapter(tmp_path: Path) -> None:
    info = make_av2_log(tmp_path)
    assert detect_pair_format(tmp_path) == "av2-log"
    pair = load_pair(tmp_path)
    assert pair.pc1.shape == (30, 3) and pair.pc2.shape == (28, 3)
    np.testing.assert_array_equal(pair.flow, info["flow"])
    assert pair.flow_kind == "gt" and pair.frame == "lidar"
    # Argoverse 2 labels count from 1 (19 = REGULAR_VEHICLE); sfl uses the challenge's ids (18).
    np.testing.assert_array_equal(pair.classes[:4], [-1, 2, -1, 18])
    assert pair.dynamic.sum() == 6 and pair.ground1.sum() == 15 and pair.ground2 is None
    np.testing.assert_allclose(pair.ego_T, info["ego"], atol=1e-12)
    assert any("city_SE3_egovehicle" in n for n in pair.notes)
    assert pair.timestamps[1] - pair.timestamps[0] == pytest.approx(0.1)
    assert pair.intensity1 is not None


def test_av2_log_next_sweep_is_the_one_after_the_pair_with_its_pose(tmp_path: Path) -> None:
    info = make_av2_log(tmp_path / "a")  # labels the first of three sweeps
    pair = load_pair(tmp_path / "a")
    nxt, ego = av2_sweep_after(*pair.source[:2])
    assert nxt.name == f"{info['stamps'][2]}.feather"
    assert ego is None  # the log's poses stop at the second sweep
    # With a pose at the third sweep, the ego motion from the source to it.
    T = [rigid([0, 0, 0.0], [10.0, 0, 0]), rigid([0, 0, 0.02], [11.0, 0.1, 0]), rigid([0, 0, 0.05], [12.1, 0.3, 0])]
    q = np.array([Rotation.from_matrix(P[:3, :3]).as_quat() for P in T])
    write_feather(tmp_path / "a" / "city_SE3_egovehicle.feather", timestamp_ns=np.array(info["stamps"], np.int64),
                  qw=q[:, 3], qx=q[:, 0], qy=q[:, 1], qz=q[:, 2], tx_m=np.array([P[0, 3] for P in T]),
                  ty_m=np.array([P[1, 3] for P in T]), tz_m=np.zeros(3))
    _, ego = av2_sweep_after(*pair.source[:2])
    np.testing.assert_allclose(ego, np.linalg.inv(T[2]) @ T[0], atol=1e-9)
    # Labels on the second sweep: the third is the pair's target, and nothing follows it.
    make_av2_log(tmp_path / "b", labelled=28)
    assert av2_sweep_after(*load_pair(tmp_path / "b").source[:2]) is None


def test_av2_log_prefers_ego_motion_npz(tmp_path: Path) -> None:
    info = make_av2_log(tmp_path, ego_npz=True)
    pair = load_pair(tmp_path, format="av2-log")
    np.testing.assert_allclose(pair.ego_T, info["ego"], atol=1e-6)
    assert any("ego_motion.npz" in n for n in pair.notes)


def test_av2_log_label_rows_must_match_one_sweep(tmp_path: Path) -> None:
    make_av2_log(tmp_path / "none", labelled=29)
    with pytest.raises(ScanFormatError, match="no sweep"):
        load_pair(tmp_path / "none")
    make_av2_log(tmp_path / "two", counts=(30, 30, 26))
    with pytest.raises(ScanFormatError, match="ambiguous"):
        load_pair(tmp_path / "two")
    make_av2_log(tmp_path / "last", counts=(26, 28, 30))
    with pytest.raises(ScanFormatError, match="no next sweep"):
        load_pair(tmp_path / "last")


def test_av2_pair_npz_adapter(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    f = tmp_path / "log_123_pair.npz"
    ego = rigid([0, 0, 0.01], [0.7, 0, 0])
    np.savez(f, pc1=rng.normal(size=(20, 3)).astype(np.float32), pc2=rng.normal(size=(22, 3)).astype(np.float32),
             intensity1=np.arange(20, dtype=np.uint8), intensity2=np.arange(22, dtype=np.uint8),
             flow=np.ones((20, 3), np.float32), classes=np.array([0, 5] * 10, np.uint8),
             dynamic=np.arange(20) < 3, is_ground_0=np.arange(20) > 15, ego_motion=ego[None].astype(np.float32))
    assert detect_pair_format(f) == "av2-pair-npz"
    pair = load_pair(f)
    assert pair.name == "log_123" and pair.flow_kind == "gt"
    np.testing.assert_array_equal(pair.classes[:2], [-1, 4])
    assert pair.intensity1.dtype == np.float32 and pair.intensity1[19] == 19.0
    assert pair.ground1.sum() == 4 and pair.dynamic.sum() == 3
    np.testing.assert_allclose(pair.ego_T, ego, atol=1e-6)


def make_icpflow(path: Path, n: int = 50) -> dict:
    rng = np.random.default_rng(5)
    pc1 = np.full((n, 3), np.nan, np.float32)
    pc2 = np.full((n, 3), np.nan, np.float32)
    pc1[:40] = rng.normal(size=(40, 3))
    pc2[:42] = rng.normal(size=(42, 3))
    idx1 = np.arange(0, 35)
    flow = np.full((n, 3), np.nan, np.float32)
    flow[:40] = 0.0
    flow[:5] = [0.3, 0.0, 0.0]
    classes = np.full(n, np.nan, np.float32)
    classes[:40] = -1
    classes[:5] = 7
    np.savez(path, pc1=pc1, pc2=pc2, gt_flow_0_1=flow, gt_flow_1_0=flow,
             pc1_flows_valid_idx=idx1, pc2_flows_valid_idx=np.arange(42), pc1_classes=classes,
             pc2_classes=classes, ground1=(np.arange(n) % 2).astype(np.float32),
             ground2=np.zeros(n, np.float32), est_flow=np.full((35, 3), 0.25, np.float32))
    return {"idx1": idx1}


def test_icpflow_npz_adapter_keeps_every_row(tmp_path: Path) -> None:
    f = tmp_path / "demo.npz"
    make_icpflow(f)
    assert detect_pair_format(f) == "icpflow-npz"
    pair = load_pair(f)
    assert pair.pc1.shape == (50, 3) and pair.valid1.sum() == 35 and pair.valid2.sum() == 42
    assert not pair.valid1[36]  # finite but not in pc1_flows_valid_idx
    np.testing.assert_array_equal(pair.ego_T, np.eye(4))
    assert any("ego-motion compensated" in n for n in pair.notes)
    assert pair.classes.dtype == np.int32 and pair.classes[0] == 7 and pair.classes[45] == -1
    assert pair.ground1.dtype == bool and pair.ground1.sum() == 25
    assert pair.dynamic.sum() == 5 and pair.flow_kind == "gt"
    peer = load_peer_flow(f)
    assert peer.shape == (50, 3) and peer.dtype == np.float32
    assert np.all(peer[:35] == 0.25) and np.isnan(peer[35:]).all()


def test_peer_flow_absent_is_an_error(tmp_path: Path) -> None:
    f = tmp_path / "p.npz"
    save_pair(f, full_pair())
    with pytest.raises(ScanFormatError, match="est_flow"):
        load_peer_flow(f)


def test_kitti_egoflow_npz_adapter(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    pc1 = rng.normal(size=(25, 4)).astype(np.float32)
    T = rigid([0, 0, 0.02], [-0.8, 0, 0])
    flow = apply_transform(T, pc1[:, :3]) - pc1[:, :3]
    f = tmp_path / "pair_000001_000002_egoflow.npz"
    np.savez(f, pc1=pc1, pc2=rng.normal(size=(27, 4)).astype(np.float32), flow_ego=flow,
             T_velo1_to_velo2=T, pose1_cam0=np.eye(4), pose2_cam0=np.eye(4), Tr_velo_to_cam0=np.eye(4))
    assert detect_pair_format(f) == "kitti-egoflow-npz"
    pair = load_pair(f)
    assert pair.flow_kind == "ego-only" and pair.name == "pair_000001_000002"
    np.testing.assert_array_equal(pair.pc1, pc1[:, :3])
    np.testing.assert_array_equal(pair.intensity1, pc1[:, 3])
    np.testing.assert_array_equal(pair.ego_T, T)
    np.savez(f, pc1=pc1, pc2=pc1, flow_ego=flow[:20])
    with pytest.raises(ScanFormatError, match="flow_ego has 20 rows"):
        load_pair(f)


def test_ddf_xyz_triple_is_converted_from_camera(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    pc1 = rng.normal(size=(16, 3)) + [0, 0, 20]
    flow = rng.normal(size=(16, 3)) * 0.5
    pc2 = rng.normal(size=(12, 3)) + [0, 0, 20]
    for name, a in (("pc1", pc1), ("pc2", pc2), ("gt_flow", flow)):
        np.savetxt(tmp_path / f"{name}.xyz", a)
    assert detect_pair_format(tmp_path) == "ddf-xyz"
    pair = load_pair(tmp_path)
    assert pair.frame == "lidar" and pair.flow_kind == "gt"
    np.testing.assert_allclose(pair.pc1, camera_to_lidar(pc1.astype(np.float32)), atol=1e-6)
    np.testing.assert_allclose(pair.flow, camera_to_lidar(flow.astype(np.float32)), atol=1e-6)
    assert pair.pc1[:, 0].mean() > 15  # camera z forward became lidar x forward
    assert any("camera frame" in n for n in pair.notes)
    np.savetxt(tmp_path / "gt_flow.xyz", flow[:10])
    with pytest.raises(ScanFormatError, match="gt_flow.xyz"):
        load_pair(tmp_path)


def make_3dsfl(root: Path, *, with_ego: bool = True, raw_swap: bool = False, pose_dim3: bool = True) -> dict:
    """A pair whose pose.npy follows the official row-vector convention p' = p @ R + t."""
    rng = np.random.default_rng(8)
    root.mkdir(parents=True, exist_ok=True)
    lidar1 = (rng.random((600, 3)) * [40, 40, 3] - [20, 20, 1.5]).astype(np.float32)
    T = rigid([0, 0, 0.08], [-0.9, 0.2, 0.0])  # column-vector truth: p2 = R p1 + t
    lidar2 = apply_transform(T, lidar1) + rng.normal(size=lidar1.shape).astype(np.float32) * 0.005
    stored1, stored2 = (lidar1[:, [1, 0, 2]], lidar2[:, [1, 0, 2]]) if raw_swap else (lidar1, lidar2)
    S = np.eye(4)[[1, 0, 2, 3]]
    T_stored = S @ T @ S if raw_swap else T
    pose = np.eye(4)
    pose[:3, :3] = T_stored[:3, :3].T  # row-vector layout
    pose[:3, 3] = T_stored[:3, 3]
    np.save(root / "pc1.npy", stored1)
    np.save(root / "pc2.npy", stored2)
    np.save(root / "pc3.npy", (stored1 + 0.1).astype(np.float32))
    np.save(root / "pose.npy", pose[None] if pose_dim3 else pose)
    np.save(root / "segmentation.npy", np.zeros(599, np.int64))  # inconsistent length, must be ignored
    if with_ego:
        np.save(root / "pc1_ego.npy", (stored1 @ pose[:3, :3] + pose[:3, 3]).astype(np.float32))
    if raw_swap:
        np.save(root / "pc1_raw.npy", np.concatenate([lidar1, rng.normal(size=(50, 3)).astype(np.float32)]))
    return {"T": T, "lidar1": lidar1}


def test_3dsfl_folder_pseudo_flow_and_row_vector_pose(tmp_path: Path) -> None:
    info = make_3dsfl(tmp_path / "p")
    assert detect_pair_format(tmp_path / "p") == "3dsfl-folder"
    pair = load_pair(tmp_path / "p")
    assert pair.flow_kind == "pseudo" and not pair.has_gt
    np.testing.assert_allclose(pair.flow, 0.1, atol=1e-5)
    np.testing.assert_allclose(pair.ego_T, info["T"], atol=1e-9)
    assert any("row vectors" in n and "pc1_ego" in n for n in pair.notes)


def test_3dsfl_pose_without_pc1_ego_is_checked_by_nearest_neighbours(tmp_path: Path) -> None:
    info = make_3dsfl(tmp_path / "p", with_ego=False, pose_dim3=False)
    pair = load_pair(tmp_path / "p")
    np.testing.assert_allclose(pair.ego_T, info["T"], atol=1e-9)
    assert any("nearest-neighbour" in n for n in pair.notes)


def test_3dsfl_unconfirmed_pose_is_left_unknown(tmp_path: Path) -> None:
    make_3dsfl(tmp_path / "p", with_ego=False)
    rng = np.random.default_rng(9)
    np.save(tmp_path / "p" / "pc2.npy", rng.random((500, 3)).astype(np.float32) * 40)  # unrelated target
    pair = load_pair(tmp_path / "p")
    assert pair.ego_T is None and any("could not be confirmed" in n for n in pair.notes)


def test_3dsfl_swapped_axes_are_restored(tmp_path: Path) -> None:
    info = make_3dsfl(tmp_path / "p", raw_swap=True)
    pair = load_pair(tmp_path / "p")
    np.testing.assert_allclose(pair.pc1, info["lidar1"], atol=0)
    np.testing.assert_allclose(pair.ego_T, info["T"], atol=1e-9)
    assert any("swapped back" in n for n in pair.notes)


def test_3dsfl_pc3_length_must_match_pc1(tmp_path: Path) -> None:
    make_3dsfl(tmp_path / "p")
    np.save(tmp_path / "p" / "pc3.npy", np.zeros((10, 3), np.float32))
    with pytest.raises(ScanFormatError, match="pc3.npy"):
        load_pair(tmp_path / "p")


def test_pair_from_two_scan_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(10)
    a, b = rng.normal(size=(12, 4)).astype(np.float32), rng.normal(size=(14, 4)).astype(np.float32)
    a.tofile(tmp_path / "000010.bin")
    b.tofile(tmp_path / "000011.bin")
    pair = load_pair((tmp_path / "000010.bin", tmp_path / "000011.bin"))
    assert pair.name == "000010-000011" and pair.flow is None and pair.flow_kind == "none"
    np.testing.assert_array_equal(pair.pc2, b[:, :3])
    cam = load_pair_from_scans(tmp_path / "000010.bin", tmp_path / "000011.bin", frame="camera")
    np.testing.assert_allclose(cam.pc1, a[:, :3] @ R_CAMERA_LIDAR, atol=1e-6)
    with pytest.raises(ValueError, match="two paths"):
        load_pair((tmp_path / "000010.bin",))


AV2_LOG = ("av2-api", "7fab2350-7eaf-3b7e-a39d-6937a4c1bede")


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


@pytest.mark.realdata
def test_real_av2_log(shared_data: Path) -> None:
    pair = load_pair(_need(shared_data.joinpath(*AV2_LOG)))
    assert pair.pc1.shape == (99229, 3) and pair.pc2.shape == (99466, 3)
    assert int(pair.dynamic.sum()) == 2037 and pair.flow_kind == "gt"
    assert (pair.classes == -1).sum() == 89832 and pair.classes.min() == -1
    before, after = median_nn(pair.pc1, pair.pc2), median_nn(pair.pc1 + pair.flow, pair.pc2)
    assert before == pytest.approx(0.074, abs=0.002) and after == pytest.approx(0.041, abs=0.002)
    derived = load_pair(_need(shared_data / "av2-api" / "derived" / "7fab2350_315966265259836000_pair.npz"))
    np.testing.assert_array_equal(derived.flow, pair.flow)
    np.testing.assert_array_equal(derived.classes, pair.classes)
    np.testing.assert_array_equal(derived.ground1, pair.ground1)
    np.testing.assert_allclose(derived.ego_T, pair.ego_T, atol=1e-6)


@pytest.mark.realdata
def test_real_icpflow_demo(shared_data: Path) -> None:
    f = _need(shared_data / "icp-flow" / "demo.npz")
    pair = load_pair(f)
    assert pair.pc1.shape == (90000, 3) and pair.valid1.sum() == 63276 and pair.valid2.sum() == 63322
    moving = pair.dynamic
    assert moving.sum() == 4250
    a, b = pair.pc1[moving], pair.pc2[pair.valid2]
    assert median_nn(a, b) == pytest.approx(0.173, abs=0.005)
    assert median_nn(a + pair.flow[moving], b) == pytest.approx(0.049, abs=0.005)
    peer = load_peer_flow(f)
    assert np.isfinite(peer[pair.valid1]).all() and np.isnan(peer[~pair.valid1]).all()


@pytest.mark.realdata
def test_real_kitti_egoflow(shared_data: Path) -> None:
    pair = load_pair(_need(shared_data / "kitti-odometry-00" / "derived" / "pair_000094_000095_egoflow.npz"))
    assert pair.flow_kind == "ego-only" and pair.intensity1 is not None
    assert median_nn(pair.pc1, pair.pc2) == pytest.approx(0.085, abs=0.003)
    assert median_nn(pair.pc1 + pair.flow, pair.pc2) == pytest.approx(0.042, abs=0.002)
    np.testing.assert_allclose(apply_transform(pair.ego_T, pair.pc1) - pair.pc1, pair.flow, atol=1e-4)


@pytest.mark.realdata
def test_real_ddf_triple(shared_data: Path) -> None:
    root = _need(shared_data / "ddf-loss")
    pair = load_pair(root)
    assert pair.pc1.shape == (8192, 3) and pair.frame == "lidar"
    assert median_nn(pair.pc1, pair.pc2) == pytest.approx(1.07, abs=0.01)
    assert median_nn(pair.pc1 + pair.flow, pair.pc2) == pytest.approx(0.035, abs=0.002)
    assert 11 < pair.pc1[:, 0].min() and pair.pc1[:, 0].max() < 36  # camera z forward is lidar x


@pytest.mark.realdata
@pytest.mark.parametrize("example, before, after", [
    ("Argoverse_Scene_Flow_Example", 0.084, 0.025),
    ("lidarKITTI_Scene_Flow_Example", 0.167, 0.039),
    ("nuScenes_Scene_Flow_Example", 0.017, 0.034),
])
def test_real_3dsfl_folders(shared_data: Path, example: str, before: float, after: float) -> None:
    root = _need(shared_data / "3dsflabelling" / example)
    folder = next(p for p in root.iterdir() if p.is_dir())
    pair = load_pair(folder)
    assert pair.flow_kind == "pseudo" and pair.ego_T is not None
    assert median_nn(pair.pc1, pair.pc2) == pytest.approx(before, abs=0.002)
    assert median_nn(pair.pc1 + pair.flow, pair.pc2) == pytest.approx(after, abs=0.002)
    if example.startswith("lidarKITTI"):
        # After undoing the x/y swap, the labeller's ego motion agrees with the KITTI GT relative pose.
        T_gt = np.load(folder / "T_gt.npy")
        np.testing.assert_allclose(pair.ego_T[:3, :3], T_gt[:3, :3], atol=1e-4)
        np.testing.assert_allclose(pair.ego_T[:3, 3], T_gt[:3, 3], atol=2e-3)


def test_corrupt_npz_gives_a_named_error(tmp_path):
    import numpy as np
    import pytest

    from sfl_core.errors import ScanFormatError
    from sfl_core.io import load_pair

    good = tmp_path / "good.npz"
    np.savez(good, pc1=np.zeros((10, 3), np.float32), pc2=np.zeros((10, 3), np.float32))
    data = good.read_bytes()
    for name, payload in (("truncated.npz", data[: len(data) // 2]), ("garbage.npz", b"PK\x03\x04" + b"\x00" * 40)):
        bad = tmp_path / name
        bad.write_bytes(payload)
        with pytest.raises(ScanFormatError, match=name):
            load_pair(bad)
