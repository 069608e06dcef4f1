"""Sensor poses: KITTI odometry pose and calibration files, Argoverse 2 city poses, relative motion.

Poses are ``(4,4) float64`` rigid transforms in the column-vector convention of
:mod:`sfl_core.types` and are named by the frames they connect: ``T_world_velo`` maps points from
the velodyne (lidar) frame into the world frame, ``p_world = T_world_velo @ p_velo``.

KITTI odometry stores ``T_world_cam0`` (camera-0 frame, y down, z forward) per frame; the lidar
pose is ``T_world_velo = T_world_cam0 @ Tr`` with ``Tr = T_cam0_velo`` from ``calib.txt``.
Argoverse 2 stores ``city_SE3_egovehicle`` per timestamp; its ego frame is z up, x forward.
nuScenes stores per sample_data record an ego pose (``ego_pose.json``, world from ego) and the
sensor's calibration (``calibrated_sensor.json``, ego from sensor); the lidar pose is their product.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import ScanFormatError

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf)", re.IGNORECASE)


def _parse_numbers(text: str, path: Path, lineno: int) -> np.ndarray:
    """Parse whitespace-separated numbers, raising a ScanFormatError naming the line on junk."""
    try:
        return np.array([float(tok) for tok in text.split()], dtype=np.float64)
    except ValueError:
        raise ScanFormatError(path, f"line {lineno} holds something that is not a number: {text.strip()[:60]!r}") from None


def _as_4x4(values: np.ndarray) -> np.ndarray:
    """Turn 12 row-major numbers of a 3x4 ``[R | t]`` into a (4,4) float64 transform."""
    T = np.eye(4)
    T[:3, :4] = values.reshape(3, 4)
    return T


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI odometry pose file: one line per frame, 12 numbers, row-major ``[R | t]`` (3x4).

    Returns ``(F,4,4) float64``: row ``i`` is ``T_world_cam0`` of frame ``i`` (camera-0 frame, the
    world being camera 0 at frame 0). Blank lines at the end are ignored; any other line that does
    not hold exactly 12 numbers raises :class:`ScanFormatError` naming the file and line number.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI pose file {path} does not exist")
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise ScanFormatError(path, "the KITTI pose file is empty")
    poses = np.empty((len(lines), 4, 4), dtype=np.float64)
    for i, line in enumerate(lines):
        values = _parse_numbers(line, path, i + 1)
        if values.size != 12:
            raise ScanFormatError(
                path, f"line {i + 1} has {values.size} numbers; a KITTI pose line has 12 (a row-major 3x4 matrix)"
            )
        poses[i] = _as_4x4(values)
    if not np.all(np.isfinite(poses)):
        bad = int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])
        raise ScanFormatError(path, f"line {bad + 1} holds a non-finite number")
    return poses


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """Read ``Tr_velo_to_cam`` (``T_cam0_velo``) as ``(4,4) float64`` from a KITTI calibration file.

    Accepted layouts:
      * an odometry ``calib.txt`` with lines ``P0: ...`` ... ``Tr: <12 numbers>``
        (also ``Tr_velo_to_cam:`` as in the object benchmark);
      * a raw-data ``calib_velo_to_cam.txt`` with ``R: <9 numbers>`` and ``T: <3 numbers>``;
      * a bare file of 12 numbers (on one line or on three lines of four), row-major 3x4.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI calibration file {path} does not exist")
    text = path.read_text()
    keyed: dict[str, tuple[int, str]] = {}
    bare: list[tuple[int, str]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        head, sep, rest = line.partition(":")
        if sep and not _NUMBER.fullmatch(head.strip()):
            keyed[head.strip()] = (lineno, rest)
        else:
            bare.append((lineno, line))
    for key in ("Tr", "Tr_velo_to_cam", "Tr_velo_cam"):
        if key in keyed:
            lineno, rest = keyed[key]
            values = _parse_numbers(rest, path, lineno)
            if values.size != 12:
                raise ScanFormatError(path, f"line {lineno} ({key}) has {values.size} numbers; expected 12 (a 3x4 matrix)")
            return _checked_rigid(_as_4x4(values), path)
    if "R" in keyed and "T" in keyed:
        R = _parse_numbers(keyed["R"][1], path, keyed["R"][0])
        t = _parse_numbers(keyed["T"][1], path, keyed["T"][0])
        if R.size != 9 or t.size != 3:
            raise ScanFormatError(path, f"R: must hold 9 numbers and T: 3 numbers, got {R.size} and {t.size}")
        T = np.eye(4)
        T[:3, :3] = R.reshape(3, 3)
        T[:3, 3] = t
        return _checked_rigid(T, path)
    if keyed and not bare:
        raise ScanFormatError(
            path, f"no 'Tr:' line (velodyne-to-camera transform) among the keys {sorted(keyed)} of this calibration file"
        )
    values = np.concatenate([_parse_numbers(line, path, lineno) for lineno, line in bare]) if bare else np.empty(0)
    if values.size != 12:
        raise ScanFormatError(
            path, f"a bare calibration file must hold 12 numbers (a row-major 3x4 Tr_velo_to_cam), got {values.size}"
        )
    return _checked_rigid(_as_4x4(values), path)


def _checked_rigid(T: np.ndarray, path: Path) -> np.ndarray:
    R = T[:3, :3]
    if not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ScanFormatError(path, "the calibration matrix is not a rigid transform (its 3x3 part is not a rotation)")
    return T


def kitti_velo_poses(poses_cam0: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Lidar poses from KITTI camera-0 poses: ``T_world_velo = T_world_cam0 @ Tr``.

    poses_cam0: (F,4,4) or (4,4) float64 ``T_world_cam0``. Tr: (4,4) ``T_cam0_velo``
    (``Tr_velo_to_cam``). Returns the same leading shape, float64. The world frame stays KITTI's
    (camera 0 at frame 0, y down); only relative motions between frames are frame-independent.
    """
    poses_cam0 = np.asarray(poses_cam0, dtype=np.float64)
    Tr = np.asarray(Tr, dtype=np.float64)
    if poses_cam0.shape[-2:] != (4, 4) or poses_cam0.ndim not in (2, 3):
        raise ValueError(f"poses_cam0 must have shape (F, 4, 4) or (4, 4), got {poses_cam0.shape}")
    if Tr.shape != (4, 4):
        raise ValueError(f"Tr must have shape (4, 4), got {Tr.shape}")
    return poses_cam0 @ Tr


def relative_transform(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``T_b_a = inv(T_world_b) @ T_world_a``: maps points of frame ``a`` into frame ``b``.

    Both inputs (4,4) (or broadcastable (...,4,4)) float64 poses into a common world frame. For a
    pair (scan 1 = a, scan 2 = b) this is the pair's ``ego_T``: ``p2 = T_b_a @ p1`` for static points.
    The inverse is computed in closed form (``R.T``, ``-R.T t``), not by a general matrix inverse.
    """
    A = np.asarray(T_world_a, dtype=np.float64)
    B = np.asarray(T_world_b, dtype=np.float64)
    if A.shape[-2:] != (4, 4) or B.shape[-2:] != (4, 4):
        raise ValueError(f"poses must have shape (..., 4, 4), got {A.shape} and {B.shape}")
    return invert_rigid(B) @ A


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4,4) transform (or a stack (...,4,4)): ``[[R.T, -R.T t], [0, 1]]``, float64."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros(T.shape, dtype=np.float64)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


_AV2_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def read_av2_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read Argoverse 2 ``city_SE3_egovehicle.feather``.

    Returns ``(timestamps_ns (F,) int64, T_city_ego (F,4,4) float64)`` sorted by timestamp. The
    file stores unit quaternions scalar-first (qw, qx, qy, qz) and translations in metres.
    """
    import pyarrow.feather as feather
    from scipy.spatial.transform import Rotation

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Argoverse 2 pose file {path} does not exist")
    try:
        table = feather.read_table(path, columns=list(_AV2_POSE_COLUMNS))
    except (KeyError, ValueError) as exc:
        raise ScanFormatError(
            path, f"not an Argoverse 2 city_SE3_egovehicle file (expected columns {', '.join(_AV2_POSE_COLUMNS)}): {exc}"
        ) from None
    except OSError as exc:
        raise ScanFormatError(path, f"not a readable feather file: {exc}") from None
    if table.num_rows == 0:
        raise ScanFormatError(path, "the pose file has no rows")
    cols = {name: table.column(name).to_numpy() for name in _AV2_POSE_COLUMNS}
    ts = cols["timestamp_ns"].astype(np.int64)
    # scipy wants scalar-last quaternions (x, y, z, w).
    quat = np.stack([cols["qx"], cols["qy"], cols["qz"], cols["qw"]], axis=1).astype(np.float64)
    trans = np.stack([cols["tx_m"], cols["ty_m"], cols["tz_m"]], axis=1).astype(np.float64)
    if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(trans))):
        raise ScanFormatError(path, "the pose file holds non-finite quaternions or translations")
    norms = np.linalg.norm(quat, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise ScanFormatError(path, f"row {int(np.argmax(np.abs(norms - 1.0)))} holds a quaternion that is not unit length")
    order = np.argsort(ts, kind="stable")
    T = np.tile(np.eye(4), (ts.size, 1, 1))
    T[:, :3, :3] = Rotation.from_quat(quat[order]).as_matrix()
    T[:, :3, 3] = trans[order]
    return ts[order], T


def find_nuscenes_tables(folder: str | Path, levels: int = 3) -> Path | None:
    """The nuScenes table folder (``v1.0-*`` holding ``sample_data.json``, ``ego_pose.json`` and
    ``calibrated_sensor.json``) in ``folder`` or up to ``levels`` folders above it, or None."""
    here = Path(folder).resolve()
    for _ in range(levels + 1):
        for cand in sorted(here.glob("v1.0-*")):
            if all((cand / f).is_file() for f in ("sample_data.json", "ego_pose.json", "calibrated_sensor.json")):
                return cand
        if here.parent == here:
            break
        here = here.parent
    return None


def _quat_translation(record: dict, path: Path) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    try:
        w, x, y, z = (float(v) for v in record["rotation"])
        t = np.asarray(record["translation"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise ScanFormatError(path, f"record {record.get('token', '?')} lacks a rotation (w, x, y, z) or a translation") from None
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = t
    return T


def read_nuscenes_lidar_poses(tables: str | Path) -> dict[str, np.ndarray]:
    """``{file name: T_world_lidar (4,4) float64}`` of every lidar sample_data record of a nuScenes
    table folder (``v1.0-mini``, ...): ``T_world_ego`` of its ego pose times ``T_ego_lidar`` of its
    calibrated sensor (quaternions scalar-first, metres). Keyed by the file's base name
    (``n008-...__LIDAR_TOP__1533151603547590.pcd.bin``). Raises :class:`ScanFormatError` naming
    the table that is not valid JSON or lacks a field."""
    import json

    root = Path(tables)

    def table(name: str) -> list[dict]:
        path = root / name
        try:
            rows = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ScanFormatError(path, f"is not a readable nuScenes table: {exc}") from None
        if not isinstance(rows, list):
            raise ScanFormatError(path, "a nuScenes table is a JSON list of records")
        return rows

    try:
        ego = {r["token"]: r for r in table("ego_pose.json")}
        calib = {r["token"]: r for r in table("calibrated_sensor.json")}
        out: dict[str, np.ndarray] = {}
        for r in table("sample_data.json"):
            name = str(r.get("filename", ""))
            if "LIDAR" not in name.upper() or not name.lower().endswith(".pcd.bin"):
                continue
            e, c = ego.get(r["ego_pose_token"]), calib.get(r["calibrated_sensor_token"])
            if e is None or c is None:
                continue
            out[Path(name).name] = _quat_translation(e, root / "ego_pose.json") @ _quat_translation(
                c, root / "calibrated_sensor.json")
    except (KeyError, TypeError) as exc:
        raise ScanFormatError(root / "sample_data.json", f"a record lacks the field {exc}") from None
    return out
