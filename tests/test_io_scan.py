"""Single-scan readers: every format round-trips, every bad input names its file, rows are kept."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sfl_core.errors import ScanFormatError
from sfl_core.io.generic import NPZ_POINT_KEYS
from sfl_core.io.scan import (
    CAMERA_NOTE,
    SCAN_EXTENSIONS,
    SCAN_FORMATS,
    detect_scan_format,
    is_scan_file,
    load_scan,
)
from sfl_core.types import Scan

RNG = np.random.default_rng(0)


def cloud(n: int = 10, cols: int = 4) -> np.ndarray:
    """(n, cols) float32 with distinct values: x, y, z in +-50 m, intensity in 0-1."""
    a = RNG.uniform(-50, 50, size=(n, cols)).astype(np.float32)
    if cols > 3:
        a[:, 3] = RNG.uniform(0, 1, size=n)
    return a


def check_scan(scan: Scan, n: int) -> None:
    assert scan.points.shape == (n, 3)
    assert scan.points.dtype == np.float32
    assert scan.points.flags.c_contiguous
    assert scan.valid.shape == (n,)
    assert scan.frame == "lidar"


def write_av2(path: Path, pts: np.ndarray, intensity=None, ring=None, **extra) -> Path:
    import pyarrow as pa
    import pyarrow.feather as feather

    cols = {c: pa.array(pts[:, i].astype(np.float16)) for i, c in enumerate("xyz")}
    if intensity is not None:
        cols["intensity"] = pa.array(intensity.astype(np.uint8))
    if ring is not None:
        cols["laser_number"] = pa.array(ring.astype(np.uint8))
    cols.update(extra)
    feather.write_feather(pa.table(cols), path)
    return path


def pcd_bytes(pts: np.ndarray, intensity: np.ndarray, ring: np.ndarray, n_declared=None) -> bytes:
    """A binary PCD with fields x y z intensity (float32) and ring (uint16), written by hand."""
    n = len(pts) if n_declared is None else n_declared
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity ring\n"
        "SIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    rows = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("r", "<u2")])
    rows["x"], rows["y"], rows["z"], rows["i"], rows["r"] = pts[:, 0], pts[:, 1], pts[:, 2], intensity, ring
    return header.encode() + rows.tobytes()


def ply_ascii(pts: np.ndarray, intensity: np.ndarray, n_declared=None) -> str:
    n = len(pts) if n_declared is None else n_declared
    header = (
        "ply\nformat ascii 1.0\ncomment hand written\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float intensity\nend_header\n"
    )
    return header + "".join(f"{x!r} {y!r} {z!r} {i!r}\n" for (x, y, z), i in zip(pts.tolist(), intensity.tolist()))


# Format detection ---------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "name, fmt",
    [
        ("000094.bin", "kitti"),
        ("n008__LIDAR_TOP__1535657659698499.pcd.bin", "nuscenes"),
        ("SWEEP.PCD.BIN", "nuscenes"),
        ("scan.BIN", "kitti"),
        ("315966265259836000.feather", "argoverse2"),
        ("pc.npy", "npy"),
        ("pair.npz", "npz"),
        ("a.pcd", "pcd"),
        ("a.ply", "ply"),
        ("pc1.xyz", "xyz"),
        ("points.txt", "xyz"),
        ("dir.with.dots/scan.bin", "kitti"),
    ],
)
def test_detect_scan_format(name, fmt):
    assert detect_scan_format(name) == fmt
    assert detect_scan_format(Path(name)) == fmt
    assert is_scan_file(name)


@pytest.mark.parametrize("name", ["cloud.las", "scan", "scan.bin.gz", "notes.md", ".bin"])
def test_unknown_extension_lists_supported(name):
    assert not is_scan_file(name)
    with pytest.raises(ScanFormatError) as e:
        detect_scan_format(name)
    assert name in str(e.value)
    assert ".pcd.bin" in str(e.value) and ".feather" in str(e.value)


def test_extension_table_is_consistent():
    assert set(SCAN_EXTENSIONS) >= {".bin", ".pcd.bin", ".feather", ".npy", ".npz", ".pcd", ".ply", ".xyz", ".txt"}
    assert {detect_scan_format("f" + ext) for ext in SCAN_EXTENSIONS} == set(SCAN_FORMATS)


def test_load_scan_unknown_extension(tmp_path):
    f = tmp_path / "cloud.las"
    f.write_bytes(b"\0" * 32)
    with pytest.raises(ScanFormatError, match="cloud.las.*supported extensions"):
        load_scan(f)


# Round trips ----------------------------------------------------------------------------------------

def test_kitti_round_trip(tmp_path):
    a = cloud(7)
    f = tmp_path / "000001.bin"
    a.tofile(f)
    s = load_scan(f)
    check_scan(s, 7)
    np.testing.assert_array_equal(s.points, a[:, :3])
    np.testing.assert_array_equal(s.intensity, a[:, 3])
    assert s.valid.all() and s.ring is None and s.timestamp is None and s.notes == ()
    assert s.path == str(f)


def test_nuscenes_round_trip(tmp_path):
    a = cloud(6, 5)
    a[:, 3] = np.arange(6) * 40.0
    a[:, 4] = [0, 31, 5, 5, 17, 2]
    f = tmp_path / "n008-2018-08-30-15-31-50-0400__LIDAR_TOP__1535657659698499.pcd.bin"
    a.tofile(f)
    s = load_scan(f)
    check_scan(s, 6)
    np.testing.assert_array_equal(s.points, a[:, :3])
    np.testing.assert_array_equal(s.intensity, a[:, 3])
    assert s.ring.dtype.kind == "i"
    np.testing.assert_array_equal(s.ring, [0, 31, 5, 5, 17, 2])
    assert s.timestamp == pytest.approx(1535657659.698499, abs=1e-6)


def test_nuscenes_without_time_in_name(tmp_path):
    a = cloud(3, 5)
    a[:, 4] = 1
    f = tmp_path / "sweep.pcd.bin"
    a.tofile(f)
    assert load_scan(f).timestamp is None


def test_argoverse2_round_trip(tmp_path):
    import pyarrow as pa

    pts = cloud(9, 3)
    inten = np.arange(9) * 25
    ring = np.array([0, 1, 2, 31, 32, 63, 7, 7, 8])
    f = write_av2(tmp_path / "315966265259836000.feather", pts, inten, ring,
                  offset_ns=pa.array(np.arange(9, dtype=np.int32) * 1000))
    s = load_scan(f)
    check_scan(s, 9)
    # float16 -> float32 is exact, so the expected values are the float16 ones.
    np.testing.assert_array_equal(s.points, pts.astype(np.float16).astype(np.float32))
    assert np.abs(s.points - pts).max() > 0  # the test data really was quantised
    np.testing.assert_array_equal(s.intensity, inten.astype(np.float32))
    assert s.intensity.dtype == np.float32
    np.testing.assert_array_equal(s.ring, ring)
    assert s.timestamp == pytest.approx(315966265.259836, abs=1e-6)
    # offset_ns becomes each row's capture time in seconds after the timestamp.
    assert s.time.dtype == np.float32
    np.testing.assert_allclose(s.time, np.arange(9) * 1e-6, rtol=1e-6)


def test_argoverse2_minimal_columns_and_odd_stem(tmp_path):
    f = write_av2(tmp_path / "sweep.feather", cloud(4, 3))
    s = load_scan(f)
    assert s.intensity is None and s.ring is None and s.timestamp is None and s.time is None


def test_argoverse2_missing_offsets_read_no_time_and_say_so(tmp_path):
    import pyarrow as pa

    f = write_av2(tmp_path / "315966265259836000.feather", cloud(3, 3),
                  offset_ns=pa.array([1000, None, 3000], type=pa.int32()))
    s = load_scan(f)
    assert s.time is None
    assert any("offset_ns has missing values" in n for n in s.notes)


def test_a_pair_carries_each_scans_capture_times(tmp_path):
    import pyarrow as pa

    from sfl_core.types import ScanPair

    f1 = write_av2(tmp_path / "315966265259836000.feather", cloud(4, 3), offset_ns=pa.array([0, 10, 20, 30], pa.int32()))
    f2 = write_av2(tmp_path / "315966265360032000.feather", cloud(5, 4), offset_ns=pa.array([5, 6, 7, 8, 9], pa.int32()))
    pair = ScanPair.from_scans(load_scan(f1), load_scan(f2))
    np.testing.assert_allclose(pair.time1, [0, 1e-8, 2e-8, 3e-8], rtol=1e-6)
    assert pair.time2.shape == (5,)
    with pytest.raises(ValueError, match="time1 must have shape"):
        dataclasses.replace(pair, time1=np.zeros(3, np.float32))


def test_argoverse2_null_coordinate_is_masked(tmp_path):
    import pyarrow as pa
    import pyarrow.feather as feather

    f = tmp_path / "1.feather"
    feather.write_feather(pa.table({"x": [1.0, None, 3.0], "y": [0.0, 0.0, 0.0], "z": [0.5, 0.5, 0.5]}), f)
    s = load_scan(f)
    np.testing.assert_array_equal(s.valid, [True, False, True])
    assert s.points[0, 0] == 1.0 and s.points[2, 0] == 3.0


def test_npy_plain_and_intensity(tmp_path):
    a = cloud(5)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", a[:, :3].astype(np.float64))
    np.save(tmp_path / "c.npy", np.arange(15, dtype=np.int16).reshape(5, 3))
    s = load_scan(tmp_path / "a.npy")
    check_scan(s, 5)
    np.testing.assert_array_equal(s.points, a[:, :3])
    np.testing.assert_array_equal(s.intensity, a[:, 3])
    b = load_scan(tmp_path / "b.npy")
    assert b.intensity is None and b.points.dtype == np.float32
    np.testing.assert_array_equal(b.points, a[:, :3])
    c = load_scan(tmp_path / "c.npy")
    np.testing.assert_array_equal(c.points[4], [12, 13, 14])


def test_npy_extra_columns_noted(tmp_path):
    np.save(tmp_path / "wide.npy", cloud(4, 6))
    s = load_scan(tmp_path / "wide.npy")
    assert any("columns 5-6 were ignored" in n for n in s.notes)


def test_npy_structured(tmp_path):
    rec = np.zeros(4, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "u1"), ("ring", "u2")])
    rec["x"], rec["y"], rec["z"] = [1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]
    rec["intensity"], rec["ring"] = [10, 20, 30, 40], [0, 1, 2, 3]
    np.save(tmp_path / "rec.npy", rec)
    s = load_scan(tmp_path / "rec.npy")
    np.testing.assert_array_equal(s.points[1], [2, 6, 10])
    np.testing.assert_array_equal(s.intensity, [10, 20, 30, 40])
    np.testing.assert_array_equal(s.ring, [0, 1, 2, 3])


def test_npz_key_selection(tmp_path):
    a, b = cloud(5, 3), cloud(6, 3)
    f = tmp_path / "pair.npz"
    np.savez(f, pc1=a, pc2=b, intensity1=np.arange(5, dtype=np.uint8), flow=np.zeros((5, 3)))
    s = load_scan(f)
    np.testing.assert_array_equal(s.points, a)
    np.testing.assert_array_equal(s.intensity, np.arange(5))
    assert "points read from npz key 'pc1'" in s.notes
    s2 = load_scan(f, key="pc2")
    np.testing.assert_array_equal(s2.points, b)
    assert s2.intensity is None


@pytest.mark.parametrize("name", NPZ_POINT_KEYS)
def test_npz_conventional_keys_win(tmp_path, name):
    a = cloud(5, 3)
    f = tmp_path / "s.npz"
    np.savez(f, **{name: a, "other": cloud(8, 3)})
    np.testing.assert_array_equal(load_scan(f).points, a)


def test_npz_single_array_and_intensity_key(tmp_path):
    a = cloud(5, 4)
    inten = np.linspace(0, 1, 5)
    f = tmp_path / "s.npz"
    np.savez(f, velo=a, intensity=inten, pose=np.eye(4)[None], stamp=np.array(3.0))
    s = load_scan(f)
    np.testing.assert_array_equal(s.points, a[:, :3])
    np.testing.assert_allclose(s.intensity, inten)  # the intensity key beats column 3


def test_pcd_binary_hand_written(tmp_path):
    pts = cloud(5, 3)
    pts[2] = np.nan
    inten = np.array([0.1, 0.2, 0.3, 0.4, 0.5], np.float32)
    ring = np.array([3, 1, 4, 1, 5])
    f = tmp_path / "a.pcd"
    f.write_bytes(pcd_bytes(pts, inten, ring))
    s = load_scan(f)
    check_scan(s, 5)
    np.testing.assert_array_equal(s.points, pts)  # NaN row kept in place (array_equal treats NaN == NaN)
    np.testing.assert_array_equal(s.valid, [True, True, False, True, True])
    np.testing.assert_array_equal(s.intensity, inten)
    np.testing.assert_array_equal(s.ring, ring)
    assert "1 of 5 rows have non-finite coordinates and are masked" in s.notes


def test_ply_ascii_hand_written(tmp_path):
    pts = cloud(4, 3)
    inten = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    f = tmp_path / "a.ply"
    f.write_text(ply_ascii(pts, inten))
    s = load_scan(f)
    np.testing.assert_array_equal(s.points, pts)
    np.testing.assert_array_equal(s.intensity, inten)


def test_ply_written_by_open3d(tmp_path):
    import open3d as o3d

    pts = cloud(20, 3).astype(np.float64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    f = tmp_path / "o3d.ply"
    assert o3d.io.write_point_cloud(str(f), pc)
    s = load_scan(f)
    np.testing.assert_allclose(s.points, pts, atol=1e-5)
    assert s.intensity is None


def test_xyz_whitespace_comma_comments(tmp_path):
    (tmp_path / "a.xyz").write_text("# x y z i\n1 2 3 0.5\n\n4\t5  6 0.25\n# end\n")
    (tmp_path / "b.txt").write_text("1.5,2,3\n-4, 5e1, 6\n")
    a = load_scan(tmp_path / "a.xyz")
    np.testing.assert_array_equal(a.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(a.intensity, [0.5, 0.25])
    b = load_scan(tmp_path / "b.txt")
    np.testing.assert_array_equal(b.points, [[1.5, 2, 3], [-4, 50, 6]])
    assert b.intensity is None


def test_xyz_single_line(tmp_path):
    (tmp_path / "one.xyz").write_text("7 8 9\n")
    np.testing.assert_array_equal(load_scan(tmp_path / "one.xyz").points, [[7, 8, 9]])


def test_explicit_format_overrides_extension(tmp_path):
    a = cloud(3)
    f = tmp_path / "scan.dat"
    a.tofile(f)
    np.testing.assert_array_equal(load_scan(f, format="kitti").points, a[:, :3])


def test_far_coordinates_are_noted(tmp_path):
    np.save(tmp_path / "utm.npy", np.array([[500000.0, 4.5e6, 10.0], [500001.0, 4.5e6, 11.0]]))
    np.save(tmp_path / "local.npy", cloud(3, 3))
    assert any("float32 resolves only" in n for n in load_scan(tmp_path / "utm.npy").notes)
    assert load_scan(tmp_path / "local.npy").notes == ()


@settings(max_examples=25, deadline=None)
@given(hnp.arrays(np.float32, st.tuples(st.integers(1, 40), st.just(4)),
                  elements=st.floats(-1e4, 1e4, width=32)))
def test_kitti_npy_xyz_agree(a):
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        a.tofile(d / "s.bin")
        np.save(d / "s.npy", a)
        np.savetxt(d / "s.xyz", a, fmt="%.9g")
        scans = [load_scan(d / n) for n in ("s.bin", "s.npy", "s.xyz")]
    for s in scans:
        np.testing.assert_array_equal(s.points, a[:, :3])
        np.testing.assert_array_equal(s.intensity, a[:, 3])


# Non-finite rows and the camera frame ----------------------------------------------------------

def test_nonfinite_rows_kept_and_masked(tmp_path):
    a = cloud(1000)
    bad = [3, 500, 999]
    a[3, 0], a[500, 2], a[999, 1] = np.nan, np.inf, -np.inf
    a.tofile(tmp_path / "s.bin")
    s = load_scan(tmp_path / "s.bin")
    check_scan(s, 1000)
    assert s.n_invalid == 3
    np.testing.assert_array_equal(np.flatnonzero(~s.valid), bad)
    np.testing.assert_array_equal(s.points, a[:, :3])
    assert "3 of 1000 rows have non-finite coordinates and are masked" in s.notes
    pts, rows = s.finite_points()
    assert len(rows) == 997 and np.isfinite(pts).all()


@pytest.mark.parametrize("ext", [".bin", ".npy", ".xyz"])
def test_all_rows_nonfinite_is_an_error(tmp_path, ext):
    a = np.full((4, 4), np.nan, np.float32)
    f = tmp_path / f"allnan{ext}"
    if ext == ".bin":
        a.tofile(f)
    elif ext == ".npy":
        np.save(f, a)
    else:
        np.savetxt(f, a)
    with pytest.raises(ScanFormatError, match="allnan.*all 4 rows have non-finite"):
        load_scan(f)


def test_camera_frame_is_converted(tmp_path):
    (tmp_path / "cam.xyz").write_text("1 2 3\nnan 0 10\n")
    s = load_scan(tmp_path / "cam.xyz", frame="camera")
    # Camera (x right, y down, z forward) -> lidar (x forward, y left, z up).
    np.testing.assert_array_equal(s.points[0], [3, -1, -2])
    assert s.frame == "lidar" and s.points.dtype == np.float32
    assert CAMERA_NOTE in s.notes
    np.testing.assert_array_equal(s.valid, [True, False])
    plain = load_scan(tmp_path / "cam.xyz")
    np.testing.assert_array_equal(plain.points[0], [1, 2, 3])
    assert CAMERA_NOTE not in plain.notes


# Bad input -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["gone.bin", "gone.pcd.bin", "gone.feather", "gone.npy", "gone.npz",
                                  "gone.pcd", "gone.ply", "gone.xyz", "gone.txt"])
def test_missing_file(tmp_path, name):
    with pytest.raises(FileNotFoundError, match=name):
        load_scan(tmp_path / name)


def test_directory_is_rejected(tmp_path):
    d = tmp_path / "frames.bin"
    d.mkdir()
    with pytest.raises(ScanFormatError, match="frames.bin.*directory"):
        load_scan(d)


@pytest.mark.parametrize("name, size, mult", [("odd.bin", 17, 16), ("odd.pcd.bin", 24, 20)])
def test_binary_size_not_a_multiple(tmp_path, name, size, mult):
    f = tmp_path / name
    f.write_bytes(b"\1" * size)
    with pytest.raises(ScanFormatError) as e:
        load_scan(f)
    msg = str(e.value)
    assert name in msg and f"size {size} bytes" in msg and f"multiple of {mult}" in msg


@pytest.mark.parametrize("name", ["empty.bin", "empty.pcd.bin", "empty.xyz", "comments.txt"])
def test_empty_files(tmp_path, name):
    f = tmp_path / name
    f.write_text("# only a comment\n\n" if name == "comments.txt" else "")
    with pytest.raises(ScanFormatError, match=f"{name}.*contains no points"):
        load_scan(f)


def test_empty_arrays(tmp_path):
    np.save(tmp_path / "e.npy", np.zeros((0, 3), np.float32))
    np.savez(tmp_path / "e.npz", points=np.zeros((0, 4)))
    for name in ("e.npy", "e.npz"):
        with pytest.raises(ScanFormatError, match=f"{name}.*contains no points"):
            load_scan(tmp_path / name)


def test_empty_feather(tmp_path):
    f = write_av2(tmp_path / "0.feather", np.zeros((0, 3), np.float32))
    with pytest.raises(ScanFormatError, match="0.feather.*contains no points"):
        load_scan(f)


def test_nuscenes_ring_not_integer(tmp_path):
    a = cloud(4, 5)
    a[:, 4] = [0, 1.5, 2, 3]
    a.tofile(tmp_path / "x.pcd.bin")
    with pytest.raises(ScanFormatError, match=r"x\.pcd\.bin.*ring index of row 1"):
        load_scan(tmp_path / "x.pcd.bin")


def test_feather_missing_columns(tmp_path):
    import pyarrow as pa
    import pyarrow.feather as feather

    f = tmp_path / "flow_labels.feather"
    feather.write_feather(pa.table({"x": [1.0], "flow_tx_m": [0.0]}), f)
    with pytest.raises(ScanFormatError) as e:
        load_scan(f)
    assert "flow_labels.feather" in str(e.value) and "y, z" in str(e.value)


def test_feather_string_coordinates(tmp_path):
    import pyarrow as pa
    import pyarrow.feather as feather

    f = tmp_path / "s.feather"
    feather.write_feather(pa.table({"x": ["a"], "y": [1.0], "z": [1.0]}), f)
    with pytest.raises(ScanFormatError, match="s.feather.*column x has type string"):
        load_scan(f)


def test_feather_garbage(tmp_path):
    f = tmp_path / "junk.feather"
    f.write_bytes(b"this is not arrow" * 10)
    with pytest.raises(ScanFormatError, match="junk.feather.*Feather"):
        load_scan(f)


@pytest.mark.parametrize(
    "arr, expect",
    [
        (np.zeros((5, 2), np.float32), r"shape \(5, 2\)"),
        (np.zeros((2, 5, 3), np.float32), r"shape \(2, 5, 3\)"),
        (np.zeros(7, np.float32), r"shape \(7,\)"),
        (np.array([["a", "b", "c"]]), "dtype <U1"),
        (np.ones((4, 3), bool), "dtype bool"),
        (np.zeros((3, 1000), np.float32), "transposed"),
    ],
)
def test_npy_bad_arrays(tmp_path, arr, expect):
    f = tmp_path / "bad.npy"
    np.save(f, arr)
    with pytest.raises(ScanFormatError, match=f"bad.npy.*{expect}"):
        load_scan(f)


def test_npy_object_array_is_not_unpickled(tmp_path):
    f = tmp_path / "obj.npy"
    np.save(f, np.array([[1, 2, 3], [4, 5, None]], dtype=object), allow_pickle=True)
    with pytest.raises(ScanFormatError, match="obj.npy.*could not be read"):
        load_scan(f)


def test_npy_structured_missing_field(tmp_path):
    f = tmp_path / "rec.npy"
    np.save(f, np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("height", "f4")]))
    with pytest.raises(ScanFormatError, match="rec.npy.*without field.*z"):
        load_scan(f)


@pytest.mark.parametrize("name", ["junk.npy", "junk.npz"])
def test_garbage_numpy_files(tmp_path, name):
    f = tmp_path / name
    f.write_bytes(b"definitely not numpy" * 5)
    with pytest.raises(ScanFormatError, match=f"{name}.*could not be read"):
        load_scan(f)


def test_npz_saved_as_npy(tmp_path):
    f = tmp_path / "real.npz"
    np.savez(f, points=cloud(3, 3))
    g = tmp_path / "renamed.npy"
    g.write_bytes(f.read_bytes())
    with pytest.raises(ScanFormatError, match="renamed.npy.*format='npz'"):
        load_scan(g)


def test_npz_missing_key_lists_keys(tmp_path):
    f = tmp_path / "pair.npz"
    np.savez(f, pc1=cloud(3, 3), flow=cloud(3, 3))
    with pytest.raises(ScanFormatError) as e:
        load_scan(f, key="pc9")
    msg = str(e.value)
    assert "pair.npz" in msg and "'pc9'" in msg and "pc1" in msg and "flow" in msg


@pytest.mark.parametrize("arrays, why", [
    ({"a": np.zeros((4, 3)), "b": np.zeros((5, 3))}, "several"),
    ({"pose": np.eye(4)[None], "label": np.zeros(4)}, "no"),
])
def test_npz_ambiguous_lists_keys(tmp_path, arrays, why):
    f = tmp_path / "amb.npz"
    np.savez(f, **arrays)
    with pytest.raises(ScanFormatError) as e:
        load_scan(f)
    msg = str(e.value)
    assert "amb.npz" in msg and f"has {why} (N, >=3)" in msg
    assert all(k in msg for k in arrays)


def test_npz_intensity_length_mismatch(tmp_path):
    f = tmp_path / "m.npz"
    np.savez(f, points=cloud(4, 3), intensity=np.zeros(3))
    with pytest.raises(ScanFormatError, match="m.npz.*'intensity' has shape"):
        load_scan(f)


@pytest.mark.parametrize("name", ["junk.pcd", "junk.ply"])
def test_pcd_ply_garbage(tmp_path, name):
    f = tmp_path / name
    f.write_text("garbage\nnot a point cloud\n")
    with pytest.raises(ScanFormatError, match=f"{name}.*could not be parsed as (PCD|PLY)"):
        load_scan(f)


def test_pcd_ply_valid_but_empty(tmp_path):
    (tmp_path / "e.pcd").write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 0\nHEIGHT 1\n"
        "POINTS 0\nDATA ascii\n"
    )
    (tmp_path / "e.ply").write_text(ply_ascii(np.zeros((0, 3)), np.zeros(0)))
    for name in ("e.pcd", "e.ply"):
        with pytest.raises(ScanFormatError, match=f"{name}.*contains no points"):
            load_scan(tmp_path / name)


def test_pcd_truncated(tmp_path):
    pts, inten, ring = cloud(5, 3), np.zeros(5, np.float32), np.zeros(5)
    f = tmp_path / "cut.pcd"
    f.write_bytes(pcd_bytes(pts, inten, ring, n_declared=8))
    with pytest.raises(ScanFormatError, match="cut.pcd.*truncated.*declares 8 points"):
        load_scan(f)


def test_ply_ascii_truncated_and_non_numeric(tmp_path):
    pts, inten = cloud(3, 3), np.ones(3, np.float32)
    (tmp_path / "cut.ply").write_text(ply_ascii(pts, inten, n_declared=5))
    with pytest.raises(ScanFormatError, match="cut.ply.*truncated.*only 3 lines"):
        load_scan(tmp_path / "cut.ply")
    text = ply_ascii(pts, inten).replace(f"{float(pts[1, 0])!r} ", "oops ", 1)
    (tmp_path / "word.ply").write_text(text)
    # Header is 9 lines, so the second vertex is line 11.
    with pytest.raises(ScanFormatError, match="word.ply.*line 11 holds non-numeric"):
        load_scan(tmp_path / "word.ply")


@pytest.mark.parametrize(
    "text, expect",
    [
        ("1 2 3\n4 five 6\n", r"line 2 is not numeric: '4 five 6'"),
        ("# header\nx y z\n1 2 3\n", r"line 2 is not numeric: 'x y z'"),
        ("1 2 3\n4 5 6 7\n", r"line 2 has 4 columns where the first row has 3"),
        ("1 2\n3 4\n", r"2 column\(s\) per line, expected at least 3"),
    ],
)
def test_xyz_bad_content(tmp_path, text, expect):
    f = tmp_path / "bad.xyz"
    f.write_text(text)
    with pytest.raises(ScanFormatError, match=f"bad.xyz.*{expect}"):
        load_scan(f)


def test_xyz_binary_content(tmp_path):
    f = tmp_path / "bin.txt"
    cloud(4).tofile(f)
    with pytest.raises(ScanFormatError, match="bin.txt.*(binary|UTF-8)"):
        load_scan(f)


def test_bad_arguments(tmp_path):
    f = tmp_path / "s.bin"
    cloud(2).tofile(f)
    with pytest.raises(ValueError, match="unknown frame 'ego'"):
        load_scan(f, frame="ego")
    with pytest.raises(ValueError, match="unknown scan format 'las'"):
        load_scan(f, format="las")
    with pytest.raises(ValueError, match="key='pc1' applies only to .npz"):
        load_scan(f, key="pc1")


# Real files -----------------------------------------------------------------------------------------

REAL_SCANS = [
    # (relative path, rows, frame of the file, has intensity, has ring)
    ("kitti-odometry-00/velodyne/000094.bin", 121618, "lidar", True, False),
    ("kitti-raw-0002/derived/0000000000.bin", 121071, "lidar", True, False),
    ("av2-api/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/sensors/lidar/315966265259836000.feather",
     99229, "lidar", True, True),
    ("deflow/test_pc0.npy", 88132, "lidar", True, False),
    ("3dsflabelling/lidarKITTI_Scene_Flow_Example/00_pair_0/pc1.npy", 44764, "lidar", False, False),
    ("ddf-loss/pc1.xyz", 8192, "camera", False, False),
]


@pytest.mark.realdata
@pytest.mark.parametrize("rel, rows, frame, has_intensity, has_ring", REAL_SCANS)
def test_real_scans(shared_data, rel, rows, frame, has_intensity, has_ring):
    f = shared_data / rel
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    s = load_scan(f, frame=frame)
    check_scan(s, rows)
    assert s.valid.all()
    assert (s.intensity is not None) == has_intensity
    assert (s.ring is not None) == has_ring
    # Every one of these clouds has its sensor near the origin and z up, within a few metres of ground.
    assert -15 < float(np.median(s.points[:, 2])) < 5
    assert float(np.median(np.linalg.norm(s.points[:, :2], axis=1))) < 60


@pytest.mark.realdata
def test_real_kitti_matches_raw_bytes(shared_data):
    f = shared_data / "kitti-odometry-00/velodyne/000094.bin"
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    s = load_scan(f)
    raw = np.fromfile(f, np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(s.points, raw[:, :3])
    assert 0.0 <= s.intensity.min() and s.intensity.max() <= 1.0


@pytest.mark.realdata
def test_real_av2_sweep(shared_data):
    f = shared_data / "av2-api/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/sensors/lidar/315966265259836000.feather"
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    s = load_scan(f)
    assert s.timestamp == pytest.approx(315966265.259836, abs=1e-6)
    assert s.ring.min() == 0 and s.ring.max() == 63  # two 32-beam sensors
    assert s.intensity.max() <= 255
    assert 0.0 <= s.time.min() and s.time.max() < 0.11  # one 10 Hz sweep


@pytest.mark.realdata
def test_real_stereo_kitti_in_camera_frame(shared_data):
    f = shared_data / "ddf-loss/pc1.xyz"
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    s = load_scan(f, frame="camera")
    raw = np.loadtxt(f)
    np.testing.assert_allclose(s.points[:, 0], raw[:, 2], rtol=1e-6)  # forward = camera z
    assert 11.0 < s.points[:, 0].min() and s.points[:, 0].max() < 36.0
    assert CAMERA_NOTE in s.notes


@pytest.mark.realdata
def test_real_nan_padded_npz(shared_data):
    f = shared_data / "icp-flow/demo.npz"
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    s = load_scan(f)
    raw = np.load(f)["pc1"]
    assert s.n_points == 90000
    assert s.n_invalid == int((~np.isfinite(raw).all(axis=1)).sum()) > 0
    assert f"{s.n_invalid} of 90000 rows have non-finite coordinates and are masked" in s.notes


def test_pcd_compressed_written_by_open3d(tmp_path):
    import open3d as o3d

    pts = cloud(50, 3)
    pts[7] = [np.nan, 1.0, 2.0]
    inten = np.linspace(0, 1, 50, dtype=np.float32)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(pts)
    pc.point.intensity = o3d.core.Tensor(inten[:, None])
    f = tmp_path / "c.pcd"
    assert o3d.t.io.write_point_cloud(str(f), pc, compressed=True)
    assert b"binary_compressed" in f.read_bytes()[:400]
    s = load_scan(f)
    np.testing.assert_array_equal(s.points, pts)
    np.testing.assert_array_equal(s.intensity, inten)
    assert s.n_invalid == 1 and not s.valid[7]
