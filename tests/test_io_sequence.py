"""Frame sequences, consecutive-pair and gap detection, and pose files (sfl_core.io.sequence / poses)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from sfl_core.errors import ScanFormatError, SequenceError
from sfl_core.frames import apply_transform
from sfl_core.io.poses import (
    invert_rigid,
    kitti_velo_poses,
    read_av2_poses,
    read_kitti_calib,
    read_kitti_poses,
    relative_transform,
)
from sfl_core.io.sequence import (
    FrameRef,
    FrameSequence,
    PairRef,
    consecutive_pairs,
    detect_sequence_format,
    load_frame_pair,
    load_sequence,
)

RNG = np.random.default_rng(0)


def random_pose(rng: np.random.Generator, scale: float = 5.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    T[:3, 3] = rng.normal(size=3) * scale
    return T


def write_kitti_bin(path: Path, n: int = 50, seed: int = 0) -> np.ndarray:
    pts = np.random.default_rng(seed).normal(size=(n, 4)).astype(np.float32) * 10
    path.parent.mkdir(parents=True, exist_ok=True)
    pts.tofile(path)
    return pts


def write_pose_file(path: Path, poses: np.ndarray) -> None:
    path.write_text("\n".join(" ".join(f"{v:.12e}" for v in P[:3].ravel()) for P in poses) + "\n")


def median_nn(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.median(cKDTree(b).query(a, workers=-1)[0]))


def test_read_kitti_poses_round_trip(tmp_path: Path) -> None:
    poses = np.stack([random_pose(RNG) for _ in range(5)])
    f = tmp_path / "poses.txt"
    write_pose_file(f, poses)
    got = read_kitti_poses(f)
    assert got.shape == (5, 4, 4) and got.dtype == np.float64
    np.testing.assert_allclose(got, poses, atol=1e-10)


def test_read_kitti_poses_bad_line_names_file_and_line(tmp_path: Path) -> None:
    f = tmp_path / "poses.txt"
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ScanFormatError, match=r"line 3 has 11 numbers") as err:
        read_kitti_poses(f)
    assert str(f) in str(err.value)
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 x 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ScanFormatError, match="line 2"):
        read_kitti_poses(f)


def test_read_kitti_calib_full_bare_and_raw_layouts(tmp_path: Path) -> None:
    Tr = random_pose(RNG, 0.3)
    row = " ".join(f"{v:.12e}" for v in Tr[:3].ravel())
    full = tmp_path / "calib.txt"
    full.write_text(f"P0: {' '.join(['7.0'] * 12)}\nP1: {' '.join(['1.0'] * 12)}\nTr: {row}\n")
    np.testing.assert_allclose(read_kitti_calib(full), Tr, atol=1e-10)
    bare = tmp_path / "bare.txt"
    bare.write_text(row + "\n")
    np.testing.assert_allclose(read_kitti_calib(bare), Tr, atol=1e-10)
    three = tmp_path / "three.txt"
    three.write_text("\n".join(" ".join(f"{v:.12e}" for v in r) for r in Tr[:3]) + "\n")
    np.testing.assert_allclose(read_kitti_calib(three), Tr, atol=1e-10)
    raw = tmp_path / "calib_velo_to_cam.txt"
    raw.write_text("calib_time: 15-Mar-2012 11:37:16\n"
                   f"R: {' '.join(f'{v:.12e}' for v in Tr[:3, :3].ravel())}\n"
                   f"T: {' '.join(f'{v:.12e}' for v in Tr[:3, 3])}\n")
    np.testing.assert_allclose(read_kitti_calib(raw), Tr, atol=1e-10)
    no_tr = tmp_path / "no_tr.txt"
    no_tr.write_text(f"P0: {' '.join(['7.0'] * 12)}\n")
    with pytest.raises(ScanFormatError, match="Tr"):
        read_kitti_calib(no_tr)
    short = tmp_path / "short.txt"
    short.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ScanFormatError, match="12 numbers"):
        read_kitti_calib(short)


def test_relative_transform_maps_frame_a_into_frame_b() -> None:
    Ta, Tb = random_pose(RNG), random_pose(RNG)
    p_a = RNG.normal(size=(20, 3))
    p_world = apply_transform(Ta, p_a)
    p_b = apply_transform(invert_rigid(Tb), p_world)
    np.testing.assert_allclose(apply_transform(relative_transform(Ta, Tb), p_a), p_b, atol=1e-9)
    np.testing.assert_allclose(invert_rigid(Ta) @ Ta, np.eye(4), atol=1e-12)


def test_kitti_velo_poses_composes_on_the_right() -> None:
    P = np.stack([random_pose(RNG) for _ in range(3)])
    Tr = random_pose(RNG, 0.3)
    out = kitti_velo_poses(P, Tr)
    np.testing.assert_allclose(out[1], P[1] @ Tr)
    with pytest.raises(ValueError, match="Tr"):
        kitti_velo_poses(P, np.eye(3))


def write_av2_pose_feather(path: Path, ts: np.ndarray, quat_wxyz: np.ndarray, trans: np.ndarray) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    table = pa.table({
        "timestamp_ns": pa.array(ts, pa.int64()),
        "qw": quat_wxyz[:, 0], "qx": quat_wxyz[:, 1], "qy": quat_wxyz[:, 2], "qz": quat_wxyz[:, 3],
        "tx_m": trans[:, 0], "ty_m": trans[:, 1], "tz_m": trans[:, 2],
    })
    feather.write_feather(table, path)


def test_read_av2_poses_scalar_first_quaternions(tmp_path: Path) -> None:
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    quat = np.array([[1.0, 0.0, 0.0, 0.0], [c, 0.0, 0.0, s]])  # identity, then +90 deg about z
    trans = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    f = tmp_path / "city_SE3_egovehicle.feather"
    write_av2_pose_feather(f, np.array([200, 100]), quat[::-1].copy(), trans[::-1].copy())
    ts, T = read_av2_poses(f)
    assert ts.tolist() == [100, 200] and ts.dtype == np.int64
    np.testing.assert_allclose(T[0], _pose(np.eye(3), [1.0, 2.0, 3.0]), atol=1e-12)
    np.testing.assert_allclose(T[1], _pose(_rz90(), [4.0, 5.0, 6.0]), atol=1e-12)
    np.testing.assert_allclose(T[1][:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def _rz90() -> np.ndarray:
    return np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_read_av2_poses_rejects_wrong_columns(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    f = tmp_path / "poses.feather"
    feather.write_feather(pa.table({"timestamp_ns": [1, 2], "x": [0.0, 1.0]}), f)
    with pytest.raises(ScanFormatError, match="city_SE3_egovehicle") as err:
        read_av2_poses(f)
    assert str(f) in str(err.value)


def make_kitti_folder(root: Path, frames: list[int], n_poses: int = 10) -> tuple[np.ndarray, np.ndarray]:
    for k in frames:
        write_kitti_bin(root / "velodyne" / f"{k:06d}.bin", seed=k)
    poses = np.stack([random_pose(np.random.default_rng(100 + i)) for i in range(n_poses)])
    Tr = random_pose(np.random.default_rng(7), 0.3)
    write_pose_file(root / "poses.txt", poses)
    (root / "calib.txt").write_text("P0: " + " ".join(["1.0"] * 12) + "\nTr: "
                                    + " ".join(f"{v:.12e}" for v in Tr[:3].ravel()) + "\n")
    (root / "times.txt").write_text("\n".join(f"{0.1 * i:.6f}" for i in range(n_poses)) + "\n")
    return poses, Tr


def test_kitti_folder_pairs_skip_missing_frames_and_carry_poses(tmp_path: Path) -> None:
    poses, Tr = make_kitti_folder(tmp_path, [0, 1, 3, 4, 5])
    seq = load_sequence(tmp_path)
    assert seq.format == "kitti" and len(seq) == 5
    assert [f.index for f in seq.frames] == [0, 1, 3, 4, 5]
    assert seq.has_poses and seq.has_timestamps
    pairs, skipped = consecutive_pairs(seq)
    assert [(seq[p.first].index, seq[p.second].index) for p in pairs] == [(0, 1), (3, 4), (4, 5)]
    assert len(skipped) == 1 and (seq[skipped[0].first].index, seq[skipped[0].second].index) == (1, 3)
    assert "no frame 2" in skipped[0].gap_reason
    assert all(p.gap_reason is None for p in pairs)

    step2 = seq.pairs(step=2)
    assert [(seq[p.first].index, seq[p.second].index) for p in step2] == [(1, 3), (3, 5)]

    pair = load_frame_pair(seq, pairs[1])
    expected = np.linalg.inv(poses[4] @ Tr) @ (poses[3] @ Tr)
    np.testing.assert_allclose(pair.ego_T, expected, atol=1e-9)
    assert pair.flow is None and pair.flow_kind == "none"
    assert pair.name == "000003-000004"
    assert pair.timestamps == pytest.approx((0.3, 0.4))
    np.testing.assert_array_equal(pair.pc1, np.fromfile(tmp_path / "velodyne" / "000003.bin", np.float32).reshape(-1, 4)[:, :3])


def test_kitti_poses_argument_needs_calibration(tmp_path: Path) -> None:
    make_kitti_folder(tmp_path, [0, 1])
    (tmp_path / "calib.txt").unlink()
    seq = load_sequence(tmp_path)
    assert not seq.has_poses and any("calib" in n for n in seq.notes)
    with pytest.raises(SequenceError, match="calib"):
        load_sequence(tmp_path, poses=tmp_path / "poses.txt")


def test_pose_rows_by_frame_number_or_position(tmp_path: Path) -> None:
    make_kitti_folder(tmp_path, [7, 8], n_poses=2)
    # Two pose rows for frames 7 and 8: frame numbers exceed the rows, so rows go by position.
    seq = load_sequence(tmp_path)
    assert seq.has_poses
    with pytest.raises(SequenceError, match="rows"):
        load_sequence(tmp_path, poses=np.stack([np.eye(4)] * 3))


def write_npy_frames(root: Path, n: int, prefix: str = "frame_") -> None:
    root.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        np.save(root / f"{prefix}{k}.npy", np.random.default_rng(k).normal(size=(30, 3)).astype(np.float32))


def test_irregular_timestamps_reject_the_long_step(tmp_path: Path) -> None:
    write_npy_frames(tmp_path, 6)
    t = np.array([0.0, 0.1, 0.2, 0.45, 0.55, 0.65])  # 0.25 s step: over 1.5x the 0.1 s median
    seq = load_sequence(tmp_path, times=t)
    assert seq.format == "folder"
    pairs, skipped = consecutive_pairs(seq)
    assert [(p.first, p.second) for p in pairs] == [(0, 1), (1, 2), (3, 4), (4, 5)]
    assert [(p.first, p.second) for p in skipped] == [(2, 3)]
    assert "over 1.5x" in skipped[0].gap_reason
    # A tolerant factor accepts it.
    assert len(consecutive_pairs(seq, max_dt_factor=3.0)[0]) == 5


def test_short_and_non_increasing_time_steps_are_rejected(tmp_path: Path) -> None:
    write_npy_frames(tmp_path, 5)
    seq = load_sequence(tmp_path, times=np.array([0.0, 0.1, 0.2, 0.3, 0.302]))
    pairs, skipped = consecutive_pairs(seq)
    assert [(p.first, p.second) for p in skipped] == [(3, 4)] and "under 0.5x" in skipped[0].gap_reason
    seq = load_sequence(tmp_path, times=np.array([0.0, 0.1, 0.1, 0.2, 0.3]))
    _, skipped = consecutive_pairs(seq)
    assert any("do not increase" in p.gap_reason for p in skipped)


def test_step_two_uses_twice_the_median_period(tmp_path: Path) -> None:
    write_npy_frames(tmp_path, 6)
    seq = load_sequence(tmp_path, times=np.arange(6) * 0.1)
    pairs, skipped = consecutive_pairs(seq, step=2)
    assert [(p.first, p.second) for p in pairs] == [(0, 2), (1, 3), (2, 4), (3, 5)]
    assert skipped == []
    with pytest.raises(ValueError, match="step"):
        consecutive_pairs(seq, step=0)


def test_folder_natural_sort_and_index_from_trailing_digits(tmp_path: Path) -> None:
    for k in (10, 9, 2, 1):
        np.save(tmp_path / f"scan{k}.npy", np.zeros((3, 3), np.float32) + k)
    seq = load_sequence(tmp_path)
    assert [f.index for f in seq.frames] == [1, 2, 9, 10]
    assert [Path(f.path).name for f in seq.frames] == ["scan1.npy", "scan2.npy", "scan9.npy", "scan10.npy"]
    assert [(seq[p.first].index, seq[p.second].index) for p in seq.pairs()] == [(1, 2), (9, 10)]
    assert seq.load(2).points[0, 0] == 9.0


def test_folder_without_numbers_pairs_by_position(tmp_path: Path) -> None:
    for name in ("b.npy", "a.npy", "c.npy"):
        np.save(tmp_path / name, np.zeros((3, 3), np.float32))
    seq = load_sequence(tmp_path)
    assert [f.index for f in seq.frames] == [None, None, None]
    assert [Path(f.path).name for f in seq.frames] == ["a.npy", "b.npy", "c.npy"]
    assert [(p.first, p.second) for p in seq.pairs()] == [(0, 1), (1, 2)]


def test_folder_of_timestamp_names_reads_times(tmp_path: Path) -> None:
    for ns in (1_000_000_000_100_000_000, 1_000_000_000_000_000_000, 1_000_000_000_200_000_000):
        np.save(tmp_path / f"{ns}.npy", np.zeros((3, 3), np.float32))
    seq = load_sequence(tmp_path)
    assert [f.index for f in seq.frames] == [None] * 3
    assert np.diff([f.timestamp for f in seq.frames]) == pytest.approx([0.1, 0.1])
    assert any("nanoseconds" in n for n in seq.notes)


def test_empty_and_mixed_folders_raise_sequence_error(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.json").write_text("{}")
    with pytest.raises(SequenceError, match="no scan files") as err:
        load_sequence(empty)
    assert str(empty) in str(err.value)
    mixed = tmp_path / "mixed"
    write_npy_frames(mixed, 2)
    write_kitti_bin(mixed / "000000.bin")
    with pytest.raises(SequenceError, match="mixes"):
        load_sequence(mixed)
    with pytest.raises(FileNotFoundError):
        load_sequence(tmp_path / "absent")


def test_construction_is_lazy_over_1000_garbage_files(tmp_path: Path) -> None:
    velo = tmp_path / "velodyne"
    velo.mkdir()
    for k in range(1000):
        (velo / f"{k:06d}.bin").write_bytes(b"garbage")  # 7 bytes: not a multiple of 16
    t0 = time.perf_counter()
    seq = load_sequence(tmp_path)
    elapsed = time.perf_counter() - t0
    assert len(seq) == 1000 and elapsed < 1.0
    assert len(seq.pairs()) == 999
    with pytest.raises(ScanFormatError):
        seq.load(500)
    with pytest.raises(IndexError):
        seq.load(1000)


def test_argoverse2_log_sequence(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    lidar = tmp_path / "sensors" / "lidar"
    lidar.mkdir(parents=True)
    stamps = [315966265259836000, 315966265360032000, 315966265459000000]
    for k, ns in enumerate(stamps):
        xyz = np.random.default_rng(k).normal(size=(40, 3)).astype(np.float16)
        feather.write_feather(pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                        "intensity": np.arange(40, dtype=np.uint8)}), lidar / f"{ns}.feather")
    rots = Rotation.from_rotvec([[0, 0, 0.0], [0, 0, 0.05], [0, 0, 0.1]])
    q = rots.as_quat()  # scalar-last
    quat_wxyz = np.stack([q[:, 3], q[:, 0], q[:, 1], q[:, 2]], axis=1)
    trans = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0.1, 0]])
    write_av2_pose_feather(tmp_path / "city_SE3_egovehicle.feather",
                           np.array([stamps[0], stamps[1], 1]), quat_wxyz, trans)  # third pose is elsewhere
    seq = load_sequence(tmp_path)
    assert seq.format == "argoverse2" and len(seq) == 3
    assert [f.index for f in seq.frames] == [None] * 3
    assert seq.frames[1].timestamp == pytest.approx(315966265.360032)
    assert seq.frames[2].pose is None and any("no pose" in n for n in seq.notes)
    pair = load_frame_pair(seq, seq.pairs()[0])
    T0 = _pose(rots[0].as_matrix(), trans[0])
    T1 = _pose(rots[1].as_matrix(), trans[1])
    np.testing.assert_allclose(pair.ego_T, np.linalg.inv(T1) @ T0, atol=1e-12)
    assert pair.intensity1 is not None
    assert load_frame_pair(seq, (1, 2)).ego_T is None


def test_nuscenes_sweep_folder_timestamps_from_names(tmp_path: Path) -> None:
    us = [1535657659698499, 1535657659748499, 1535657659798499]
    for k, u in enumerate(reversed(us)):
        rows = np.random.default_rng(k).normal(size=(20, 5)).astype(np.float32)
        rows[:, 4] = np.arange(20) % 32  # ring index
        rows.tofile(tmp_path / f"n008-2018-08-30-15-31-50-0400__LIDAR_TOP__{u}.pcd.bin")
    assert detect_sequence_format(tmp_path) == "nuscenes"
    seq = load_sequence(tmp_path)
    assert [f.timestamp for f in seq.frames] == pytest.approx([u * 1e-6 for u in us])
    assert [(p.first, p.second) for p in seq.pairs()] == [(0, 1), (1, 2)]
    assert seq.load(0).n_points == 20


def test_frames_npz_sequence(tmp_path: Path) -> None:
    f = tmp_path / "frames.npz"
    arrays = {}
    for k in range(4):
        arrays[f"xyz_{k}"] = np.random.default_rng(k).normal(size=(10 + k, 3)).astype(np.float32)
        arrays[f"reflectivity_{k}"] = np.arange(10 + k, dtype=np.uint16)
        arrays[f"ring_{k}"] = np.zeros(10 + k, dtype=np.uint8)
    poses = np.stack([random_pose(np.random.default_rng(k))[:3] for k in range(4)])
    np.savez(f, **arrays, frame_id=np.array([50, 51, 53, 54]), timestamps_ns=np.zeros(4, np.int64),
             poses_kitti_3x4=poses)
    seq = load_sequence(f)
    assert seq.format == "frames-npz" and len(seq) == 4
    assert [fr.index for fr in seq.frames] == [50, 51, 53, 54]
    assert not seq.has_timestamps and any("all equal" in n for n in seq.notes)
    assert [(p.first, p.second) for p in seq.pairs()] == [(0, 1), (2, 3)]
    scan = seq.load(2)
    assert scan.n_points == 12 and scan.intensity is not None and scan.ring is not None
    pair = load_frame_pair(seq, PairRef(2, 3))
    np.testing.assert_allclose(pair.ego_T, relative_transform(_pose(poses[2][:, :3], poses[2][:, 3]),
                                                              _pose(poses[3][:, :3], poses[3][:, 3])), atol=1e-12)
    assert pair.name == "frames:xyz_2-xyz_3"


def test_frames_npz_uses_frame_stamps(tmp_path: Path) -> None:
    f = tmp_path / "stamped.npz"
    np.savez(f, **{f"xyz_{k}": np.zeros((5, 3), np.float32) for k in range(12)},
             frame_stamp_s=np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 10.05]) * 0.1 + 100.0)
    seq = load_sequence(f, format="frames-npz")
    pairs, skipped = consecutive_pairs(seq)
    assert len(pairs) == 10 and [(p.first, p.second) for p in skipped] == [(10, 11)]


def test_rejected_pair_ref_cannot_be_loaded(tmp_path: Path) -> None:
    write_npy_frames(tmp_path, 2)
    seq = load_sequence(tmp_path)
    with pytest.raises(ValueError, match="rejected"):
        load_frame_pair(seq, PairRef(0, 1, "frames missing"))


def test_frame_sequence_can_be_built_in_memory(tmp_path: Path) -> None:
    write_npy_frames(tmp_path, 3)
    refs = [FrameRef(index=k, path=str(tmp_path / f"frame_{k}.npy")) for k in (0, 2)]
    seq = FrameSequence(refs, format="folder", root=tmp_path)
    assert seq.pairs() == [] and seq.pair_report()[1][0].first == 0


@pytest.mark.realdata
def test_real_kitti_odometry_sequence(shared_data: Path) -> None:
    root = shared_data / "kitti-odometry-00"
    if not (root / "velodyne").is_dir():
        pytest.skip("kitti-odometry-00 sample is absent")
    seq = load_sequence(root, poses=root / "poses" / "KITTI_00_gt.txt",
                        calib=root / "derived" / "calib_Tr_velo_to_cam0_seq00.txt",
                        times=root / "poses" / "KITTI_00_gt_times.txt")
    assert seq.format == "kitti" and [f.index for f in seq.frames] == [94, 95, 198, 199]
    pairs, skipped = consecutive_pairs(seq)
    assert [(seq[p.first].index, seq[p.second].index) for p in pairs] == [(94, 95), (198, 199)]
    assert [(seq[p.first].index, seq[p.second].index) for p in skipped] == [(95, 198)]
    pair = load_frame_pair(seq, pairs[0])
    with np.load(root / "derived" / "pair_000094_000095_egoflow.npz") as z:
        np.testing.assert_allclose(pair.ego_T, z["T_velo1_to_velo2"], atol=1e-6)
        np.testing.assert_array_equal(pair.pc1, z["pc1"][:, :3])
    assert pair.timestamps[1] - pair.timestamps[0] == pytest.approx(0.104, abs=0.01)


@pytest.mark.realdata
def test_real_kitti_pose_file_and_calibration(shared_data: Path) -> None:
    root = shared_data / "kitti-odometry-00"
    if not (root / "poses" / "KITTI_00_gt.txt").is_file():
        pytest.skip("KITTI_00_gt.txt is absent")
    poses = read_kitti_poses(root / "poses" / "KITTI_00_gt.txt")
    assert poses.shape == (4541, 4, 4)
    Tr = read_kitti_calib(root / "derived" / "calib_Tr_velo_to_cam0_seq00.txt")
    V = kitti_velo_poses(poses, Tr)
    for a, b in ((94, 95), (198, 199)):
        with np.load(root / "derived" / f"pair_{a:06d}_{b:06d}_egoflow.npz") as z:
            np.testing.assert_allclose(relative_transform(V[a], V[b]), z["T_velo1_to_velo2"], atol=1e-6)
            np.testing.assert_allclose(Tr, z["Tr_velo_to_cam0"], atol=1e-12)


@pytest.mark.realdata
def test_real_av2_log_as_sequence(shared_data: Path) -> None:
    root = shared_data / "av2-api" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    if not root.is_dir():
        pytest.skip("av2-api log is absent")
    seq = load_sequence(root)
    assert seq.format == "argoverse2" and len(seq) == 2 and seq.has_poses
    pair = load_frame_pair(seq, seq.pairs()[0])
    assert pair.pc1.shape == (99229, 3) and pair.pc2.shape == (99466, 3)
    with np.load(root / "ego_motion.npz") as z:
        np.testing.assert_allclose(pair.ego_T, z["ego_motion"][0], atol=2e-3)
    assert pair.timestamps[1] - pair.timestamps[0] == pytest.approx(0.1, abs=0.001)


@pytest.mark.realdata
def test_real_ouster_frames_npz(shared_data: Path) -> None:
    f = shared_data / "ouster-sdk" / "derived" / "OS-1-128_v2.3.0_1024x10_lb_n3_frames.npz"
    if not f.is_file():
        pytest.skip("ouster-sdk derived npz is absent")
    seq = load_sequence(f)
    assert seq.format == "frames-npz" and [fr.index for fr in seq.frames] == [1795, 1796, 1797]
    assert seq.has_poses and not seq.has_timestamps
    assert [(p.first, p.second) for p in seq.pairs()] == [(0, 1), (1, 2)]
    pair = load_frame_pair(seq, seq.pairs()[0])
    a, b = pair.pc1[pair.valid1][::4], pair.pc2[pair.valid2]
    before, after = median_nn(a, b), median_nn(apply_transform(pair.ego_T, a), b)
    assert before == pytest.approx(0.072, abs=0.01) and after == pytest.approx(0.048, abs=0.01)
    osf = load_sequence(shared_data / "ouster-sdk" / "derived" / "osf_fw_3.2_10scans_frames.npz")
    assert len(osf) == 10 and len(osf.pairs()) == 9 and not osf.has_poses


@pytest.mark.realdata
def test_real_veloview_frames_npz(shared_data: Path) -> None:
    d = shared_data / "veloview" / "derived"
    if not d.is_dir():
        pytest.skip("veloview derived npz files are absent")
    mont = load_sequence(d / "monterey-first-100-packets_frames.npz")
    assert len(mont) == 18 and mont.has_timestamps
    pairs, skipped = consecutive_pairs(mont)
    assert len(pairs) + len(skipped) == 17
    # The last frame of the 20 Hz indoor file starts 2 ms after the one before: a partial frame.
    vlp = load_sequence(d / "vlp-16-test-90deg-1-50-frames_frames.npz")
    pairs, skipped = consecutive_pairs(vlp)
    assert len(vlp) == 51 and len(pairs) == 49
    assert [(p.first, p.second) for p in skipped] == [(49, 50)]
    scan = vlp.load(0)
    assert scan.n_points == 14370 and scan.intensity is not None and scan.timestamp == pytest.approx(vlp[0].timestamp)
