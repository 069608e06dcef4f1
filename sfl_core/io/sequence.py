"""Ordered, lazily loaded sequences of LiDAR frames, and the consecutive pairs they hold.

``load_sequence(path)`` lists the frames of a recording (file names, frame numbers, timestamps,
poses) without reading any point cloud; ``FrameSequence.load(i)`` reads one scan on demand.

Layouts understood (``format=``):

=============== ============================================================================
``kitti``       KITTI odometry sequence folder: ``velodyne/NNNNNN.bin``; optional ``calib.txt``,
                ``times.txt`` and ``poses.txt`` (or the official ``../../poses/<seq>.txt``)
``argoverse2``  Argoverse 2 log: ``sensors/lidar/<timestamp_ns>.feather``; optional
                ``city_SE3_egovehicle.feather``
``nuscenes``    a folder of ``<scene>__LIDAR_TOP__<timestamp_us>.pcd.bin`` sweeps; poses from the
                ``v1.0-*`` tables (ego_pose, calibrated_sensor) in it or up to 3 folders above
``folder``      any folder of scans of one file type, natural-sorted by name
``frames-npz``  one ``.npz`` holding frames ``xyz_0, xyz_1, ...`` (+ ``intensity_k`` or
                ``reflectivity_k``, ``ring_k``, ``frame_id``, ``frame_stamp_s``/``timestamps_ns``,
                ``poses_kitti_3x4``)
=============== ============================================================================

Poses are ``T_world_sensor`` (4,4) float64 of the lidar frame; a pair's ``ego_T`` is
``inv(pose2) @ pose1``. Pairing is strict: see :func:`consecutive_pairs`.
"""

from __future__ import annotations

import dataclasses
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from ..errors import ScanFormatError, SequenceError
from ..types import Scan, ScanPair
from .poses import (
    find_nuscenes_tables,
    kitti_velo_poses,
    read_av2_poses,
    read_kitti_calib,
    read_kitti_poses,
    read_nuscenes_lidar_poses,
    relative_transform,
)
from .scan import SCAN_EXTENSIONS, ScanFormat, load_scan, scan_from_arrays

SequenceFormat = Literal["auto", "kitti", "argoverse2", "nuscenes", "folder", "frames-npz"]
SEQUENCE_FORMATS: tuple[str, ...] = ("auto", "kitti", "argoverse2", "nuscenes", "folder", "frames-npz")

# Trailing numbers at or above this value are read as timestamps, not frame numbers (see _stem_time).
_TIMESTAMP_FLOOR = 10**9
# Files in a scan folder that share a scan extension but are sidecars, not scans.
_SIDECAR = re.compile(r"^(calib|times|poses?|readme|license|meta)", re.IGNORECASE)
_FRAME_KEY = re.compile(r"^xyz_(\d+)$")
_NUSCENES_NAME = re.compile(r"__(\d+)\.pcd\.bin$", re.IGNORECASE)


@dataclass(frozen=True, eq=False)
class FrameRef:
    """One frame of a sequence, not yet read.

    index: frame number parsed from the name (``000095.bin`` -> 95) or stored in the file
        (``frame_id``); None when the sequence has no frame numbers.
    path: the file holding the frame.
    timestamp: seconds, or None when unknown.
    pose: (4,4) float64 ``T_world_sensor`` of the lidar frame, or None.
    key: array name inside a multi-frame ``.npz`` (``"xyz_3"``), None for one-scan files.
    """

    index: int | None
    path: str
    timestamp: float | None = None
    pose: np.ndarray | None = None
    key: str | None = None

    @property
    def name(self) -> str:
        """Short id: the file stem, plus the frame key for multi-frame files."""
        stem = _strip_scan_suffix(Path(self.path).name)
        return f"{stem}:{self.key}" if self.key else stem


@dataclass(frozen=True)
class PairRef:
    """Two frames of a sequence by position: ``first`` is the source scan, ``second`` the target.

    gap_reason: None for a pair that may be used; for a rejected candidate (see
        :func:`consecutive_pairs`), one sentence saying why it is not consecutive.
    """

    first: int
    second: int
    gap_reason: str | None = None


class FrameSequence:
    """An ordered list of frames read on demand.

    frames: the :class:`FrameRef` records, in recording order.
    format: the layout the sequence was read from (one of :data:`SEQUENCE_FORMATS` but ``"auto"``).
    root: the folder (or multi-frame file) the sequence came from.
    scan_format: the scan reader used for every frame, or None to pick it per file by extension.
    notes: remarks made while listing the frames (e.g. poses that could not be matched).
    """

    def __init__(
        self,
        frames: Sequence[FrameRef],
        *,
        format: str,
        root: str | Path,
        scan_format: ScanFormat | None = None,
        notes: Sequence[str] = (),
    ) -> None:
        self.frames: list[FrameRef] = list(frames)
        self.format = format
        self.root = str(root)
        self.scan_format = scan_format
        self.notes: tuple[str, ...] = tuple(notes)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> FrameRef:
        return self.frames[i]

    def __repr__(self) -> str:
        return f"FrameSequence({len(self)} frames, format={self.format!r}, root={self.root!r})"

    @property
    def has_poses(self) -> bool:
        """True when every frame has a pose."""
        return bool(self.frames) and all(f.pose is not None for f in self.frames)

    @property
    def has_timestamps(self) -> bool:
        """True when every frame has a timestamp."""
        return bool(self.frames) and all(f.timestamp is not None for f in self.frames)

    def load(self, i: int) -> Scan:
        """Read frame ``i`` (a position, negative counts from the end) as a lidar-frame :class:`Scan`.

        The scan's ``timestamp`` is the sequence's when the file itself carries none.
        """
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame position {i} is out of range for a sequence of {len(self)} frames")
        ref = self.frames[i]
        scan = load_frame(ref.path, format=self.scan_format, key=ref.key)
        if ref.timestamp is not None and scan.timestamp is None:
            scan = dataclasses.replace(scan, timestamp=ref.timestamp)
        return scan

    def pairs(self, step: int = 1) -> list[PairRef]:
        """The usable consecutive pairs (see :func:`consecutive_pairs` for the rules)."""
        return consecutive_pairs(self, step=step)[0]

    def pair_report(self, step: int = 1) -> tuple[list[PairRef], list[PairRef]]:
        """``(pairs, skipped)``: usable pairs and the rejected candidates with their ``gap_reason``."""
        return consecutive_pairs(self, step=step)


def consecutive_pairs(
    seq: FrameSequence,
    *,
    step: int = 1,
    max_dt_factor: float = 1.5,
    min_dt_factor: float = 0.5,
) -> tuple[list[PairRef], list[PairRef]]:
    """Pair frames that are truly ``step`` frames apart; return ``(pairs, skipped)``.

    seq: the sequence (frames in recording order).
    step: frame distance of a pair (1 = adjacent frames, 2 = every other frame).
    max_dt_factor / min_dt_factor: with timestamps, a pair whose time step is over
        ``max_dt_factor`` (or under ``min_dt_factor``) times ``step`` x the median frame period is
        rejected as a gap (or as a partial / duplicated frame).

    Rules: with frame numbers, the second frame's number must equal the first's + ``step``
    (000095 is never paired with 000198); without them, positions ``i`` and ``i + step`` are
    candidates. Timestamps, when every frame has one, are checked on top. ``pairs`` holds
    :class:`PairRef` with ``gap_reason=None``; ``skipped`` holds the rejected candidates (the frame
    and the next one available) with a one-sentence ``gap_reason``. The last frames, which have no
    successor at all, are in neither list.
    """
    if not isinstance(step, (int, np.integer)) or isinstance(step, bool) or step < 1:
        raise ValueError(f"step must be a positive integer, got {step!r}")
    if not max_dt_factor > 1.0 or not 0.0 <= min_dt_factor < 1.0:
        raise ValueError(
            f"max_dt_factor must be > 1 and min_dt_factor in [0, 1), got {max_dt_factor} and {min_dt_factor}"
        )
    step = int(step)
    n = len(seq)
    frames = seq.frames
    with_index = n > 0 and all(f.index is not None for f in frames)

    candidates: list[tuple[int, int, str | None]] = []
    if with_index:
        idx = np.array([f.index for f in frames], dtype=np.int64)
        order = np.argsort(idx, kind="stable")
        sorted_idx = idx[order]
        if np.any(np.diff(sorted_idx) == 0):
            raise SequenceError(seq.root, "two frames share one frame number, so consecutive frames are ambiguous")
        target = idx + step
        pos = np.searchsorted(sorted_idx, target)
        for i in range(n):
            if pos[i] >= n:
                continue  # No frame at or past the target: the sequence ends here.
            j = int(order[pos[i]])
            if sorted_idx[pos[i]] == target[i]:
                candidates.append((i, j, None))
            else:
                candidates.append((i, j, f"frame {idx[i]} has no frame {target[i]} after it "
                                         f"(frames missing; the next one from there is {idx[j]})"))
    else:
        idx = None
        candidates = [(i, i + step, None) for i in range(n - step)]

    if n > 1 and all(f.timestamp is not None for f in frames):
        candidates = _check_time_steps(seq, candidates, idx, step, max_dt_factor, min_dt_factor)

    pairs = [PairRef(i, j) for i, j, why in candidates if why is None]
    skipped = [PairRef(i, j, why) for i, j, why in candidates if why is not None]
    return pairs, skipped


def _check_time_steps(
    seq: FrameSequence,
    candidates: list[tuple[int, int, str | None]],
    idx: np.ndarray | None,
    step: int,
    max_dt_factor: float,
    min_dt_factor: float,
) -> list[tuple[int, int, str | None]]:
    """Reject candidates whose time step is far from ``step`` median frame periods."""
    t = np.array([f.timestamp for f in seq.frames], dtype=np.float64)
    if idx is not None:
        order = np.argsort(idx, kind="stable")
        dt = np.diff(t[order])
        dn = np.diff(idx[order]).astype(np.float64)
        per_frame = dt / dn
    else:
        per_frame = np.diff(t)
    positive = per_frame[per_frame > 0]
    period = float(np.median(positive)) if positive.size else None
    out = []
    for i, j, why in candidates:
        if why is None:
            dt_ij = t[j] - t[i]
            if dt_ij <= 0:
                why = f"timestamps do not increase from frame {i} to frame {j} ({t[i]:.6f} s, {t[j]:.6f} s)"
            elif period is not None:
                expected = period * step
                if dt_ij > max_dt_factor * expected:
                    why = (f"time step {dt_ij:.4f} s from frame {i} to {j} is over {max_dt_factor:g}x the "
                           f"expected {expected:.4f} s (frames missing?)")
                elif dt_ij < min_dt_factor * expected:
                    why = (f"time step {dt_ij:.4f} s from frame {i} to {j} is under {min_dt_factor:g}x the "
                           f"expected {expected:.4f} s (partial or repeated frame?)")
        out.append((i, j, why))
    return out


def load_frame(path: str | Path, *, format: ScanFormat | None = None, key: str | None = None) -> Scan:
    """Read one registered frame: a scan file, a frame ``xyz_<k>`` of a multi-frame ``.npz`` (with
    its own intensity / reflectivity and ring arrays), or the ``key`` array of an ``.npz`` scan."""
    if key and _FRAME_KEY.match(key) and str(path).lower().endswith(".npz"):
        return _load_npz_frame(str(path), key)
    return load_scan(path, format=format, key=key or None)


def load_frame_pair(seq: FrameSequence, pair_ref: PairRef | tuple[int, int]) -> ScanPair:
    """Read the two frames of ``pair_ref`` as a :class:`ScanPair` in the lidar frame.

    ``ego_T = inv(pose2) @ pose1`` ((4,4) float64, maps scan-1 points into scan 2's frame) when
    both frames have poses. ``flow`` stays None and ``flow_kind`` ``"none"``: poses are not a flow
    label.
    """
    if isinstance(pair_ref, PairRef):
        if pair_ref.gap_reason is not None:
            raise ValueError(f"pair ({pair_ref.first}, {pair_ref.second}) was rejected: {pair_ref.gap_reason}")
        i, j = pair_ref.first, pair_ref.second
    else:
        i, j = (int(v) for v in pair_ref)
    scan1, scan2 = seq.load(i), seq.load(j)
    ref1, ref2 = seq.frames[i], seq.frames[j]
    ego_T = None
    notes: tuple[str, ...] = ()
    if ref1.pose is not None and ref2.pose is not None:
        ego_T = relative_transform(ref1.pose, ref2.pose)
        notes = (f"ego_T from the {seq.format} sequence poses",)
    if ref1.key is not None and ref2.key is not None and ref1.path == ref2.path:
        name = f"{ref1.name}-{ref2.key}"
    else:
        name = f"{ref1.name}-{ref2.name}"
    pair = ScanPair.from_scans(scan1, scan2, name=name, ego_T=ego_T)
    return dataclasses.replace(pair, notes=pair.notes + notes) if notes else pair


def load_sequence(
    path: str | Path,
    *,
    format: SequenceFormat = "auto",
    poses: str | Path | np.ndarray | None = None,
    calib: str | Path | np.ndarray | None = None,
    times: str | Path | np.ndarray | None = None,
) -> FrameSequence:
    """List the frames of a recording without reading any scan.

    path: a sequence folder, or a multi-frame ``.npz`` for ``"frames-npz"``.
    format: the layout (module docstring); ``"auto"`` detects it from the folder's content.
    poses: a pose source overriding the one found in the folder: a KITTI pose text file (row ``k``
        is frame number ``k``; or row ``k`` is position ``k`` when the frame numbers exceed the
        rows and the counts agree), an Argoverse 2 ``city_SE3_egovehicle.feather``, or an array
        (F,4,4) / (F,3,4) / (F,12). For ``"kitti"`` these are ``T_world_cam0`` and need ``calib``;
        for other layouts they are ``T_world_sensor`` (``calib`` is applied when given).
    calib: KITTI calibration file (see :func:`read_kitti_calib`) or a (4,4) / (3,4) ``Tr_velo_to_cam``.
    times: seconds per frame, a text file (one number per line, row ``k`` = frame number ``k``) or an array.

    Raises :class:`SequenceError` naming the folder when it holds no scans, mixes scan types, or
    the poses do not fit the frames.
    """
    if format not in SEQUENCE_FORMATS:
        raise ValueError(f"unknown sequence format {format!r}; expected one of {', '.join(SEQUENCE_FORMATS)}")
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"sequence path {root} does not exist")
    fmt = detect_sequence_format(root) if format == "auto" else format
    Tr = None if calib is None else _read_calib_source(calib)
    if fmt == "frames-npz":
        seq = _frames_npz_sequence(root)
    else:
        if not root.is_dir():
            raise SequenceError(root, f"a {fmt!r} sequence must be a folder, but this is a file")
        if fmt == "kitti":
            seq = _kitti_sequence(root, calib=Tr)
        elif fmt == "argoverse2":
            seq = _av2_sequence(root)
        elif fmt == "nuscenes":
            seq = _nuscenes_sequence(root)
        else:
            seq = _folder_sequence(root)

    notes = list(seq.notes)
    frames = seq.frames
    if times is not None:
        t = _read_times(times)
        rows = _rows_for(frames, len(t), root, "times")
        frames = [dataclasses.replace(f, timestamp=float(t[r])) for f, r in zip(frames, rows)]
        notes.append("timestamps from the times= argument")
    if poses is not None:
        P = _read_pose_source(poses, root)
        if fmt == "kitti":
            if Tr is None:
                if not (root / "calib.txt").is_file():
                    raise SequenceError(
                        root, "KITTI poses are camera-0 poses and need the velodyne-to-camera calibration; "
                        "pass calib= or add calib.txt to the folder"
                    )
                Tr = read_kitti_calib(root / "calib.txt")
            P = kitti_velo_poses(P, Tr)
        elif Tr is not None:
            P = kitti_velo_poses(P, Tr)
        rows = _rows_for(frames, len(P), root, "poses")
        frames = [dataclasses.replace(f, pose=P[r]) for f, r in zip(frames, rows)]
        notes = [n for n in notes if not n.startswith(("poses from", "found "))]
        notes.append("poses from the poses= argument")
    return FrameSequence(frames, format=seq.format, root=seq.root, scan_format=seq.scan_format, notes=notes)


def detect_sequence_format(path: str | Path) -> str:
    """Return the sequence layout of ``path`` from its content (module docstring), or raise SequenceError."""
    p = Path(path)
    if p.is_file():
        if p.name.lower().endswith(".npz") and npz_frame_keys(p):
            return "frames-npz"
        raise SequenceError(p, "is a file but not a multi-frame .npz (keys xyz_0, xyz_1, ...); pass a folder of scans")
    if (p / "velodyne").is_dir() and any((p / "velodyne").glob("*.bin")):
        return "kitti"
    if (p / "sensors" / "lidar").is_dir() and any((p / "sensors" / "lidar").glob("*.feather")):
        return "argoverse2"
    scans = _list_scans(p)
    if not scans:
        raise SequenceError(p, f"holds no scan files (looked for {', '.join(SCAN_EXTENSIONS)}, velodyne/, sensors/lidar/)")
    if all(_NUSCENES_NAME.search(s.name) for s in scans):
        return "nuscenes"
    return "folder"


def _kitti_sequence(root: Path, calib: np.ndarray | None = None) -> FrameSequence:
    """``velodyne/*.bin`` plus the optional ``calib.txt``, ``times.txt`` and ``poses.txt``."""
    files = sorted((root / "velodyne").glob("*.bin"))
    if not files:
        raise SequenceError(root / "velodyne", "holds no .bin scans")
    bad = [f.name for f in files if not f.stem.isdigit()]
    if bad:
        raise SequenceError(root / "velodyne", f"KITTI scans are named by frame number, but found {bad[0]!r}")
    idx = [int(f.stem) for f in files]
    order = np.argsort(idx, kind="stable")
    frames = [FrameRef(index=idx[k], path=str(files[k])) for k in order]
    notes: list[str] = []

    times_file = root / "times.txt"
    if times_file.is_file():
        t = _read_times(times_file)
        rows = _rows_for(frames, len(t), times_file, "times")
        frames = [dataclasses.replace(f, timestamp=float(t[r])) for f, r in zip(frames, rows)]

    if all(f.timestamp is None for f in frames):
        side_times = _kitti_times_file(root)
        if side_times is not None:
            t = _read_times(side_times)
            try:
                rows = _rows_for(frames, len(t), side_times, "times")
            except SequenceError as exc:
                notes.append(f"{side_times} is not used: {exc.problem}")
            else:
                frames = [dataclasses.replace(f, timestamp=float(t[r])) for f, r in zip(frames, rows)]
                notes.append(f"timestamps from {side_times}")

    pose_file = _kitti_pose_file(root)
    if pose_file is not None:
        calib_file = None
        if calib is None:
            calib_file = _kitti_calib_file(root)
            if calib_file is not None:
                calib = read_kitti_calib(calib_file)
        if calib is None:
            notes.append(f"found {pose_file} but no calibration (calib.txt, or calib*.txt in a subfolder), "
                         "so frames have no lidar poses; pass calib= (sfl import --calib FILE)")
        else:
            P = kitti_velo_poses(read_kitti_poses(pose_file), calib)
            try:
                rows = _rows_for(frames, len(P), pose_file, "poses")
            except SequenceError as exc:
                notes.append(f"{pose_file} is not used: {exc.problem}")
            else:
                frames = [dataclasses.replace(f, pose=P[r]) for f, r in zip(frames, rows)]
                notes.append(f"poses from {pose_file}" + (f" with the calibration {calib_file}" if calib_file else ""))
    return FrameSequence(frames, format="kitti", root=root, scan_format="kitti", notes=notes)


def _kitti_pose_file(root: Path) -> Path | None:
    """The KITTI pose file of a sequence folder: ``poses.txt``, ``poses/<name>.txt``, the one pose
    file in ``poses/`` (``*times*`` files aside), or the official ``../../poses/<name>.txt``."""
    for cand in (root / "poses.txt", root / "poses" / f"{root.name}.txt"):
        if cand.is_file():
            return cand
    folder = root / "poses"
    if folder.is_dir():
        found = sorted(f for f in folder.glob("*.txt") if "time" not in f.name.lower())
        if len(found) == 1:
            return found[0]
    official = root.parent.parent / "poses" / f"{root.name}.txt"
    return official if official.is_file() else None


def _kitti_times_file(root: Path) -> Path | None:
    """``times.txt`` is read by the caller; else the one ``poses/*times*.txt`` (evo's layout)."""
    folder = root / "poses"
    if folder.is_dir():
        found = sorted(f for f in folder.glob("*.txt") if "time" in f.name.lower())
        if len(found) == 1:
            return found[0]
    return None


def _kitti_calib_file(root: Path) -> Path | None:
    """``calib.txt``, else the one readable ``calib*.txt`` in a direct subfolder of ``root``."""
    if (root / "calib.txt").is_file():
        return root / "calib.txt"
    found = sorted(f for f in root.glob("*/calib*.txt") if f.is_file())
    usable = []
    for f in found:
        try:
            read_kitti_calib(f)
        except (ValueError, OSError):
            continue
        usable.append(f)
    return usable[0] if len(usable) == 1 else None


def _av2_sequence(root: Path) -> FrameSequence:
    """``sensors/lidar/<ns>.feather``, poses from ``city_SE3_egovehicle.feather`` matched exactly."""
    lidar = root / "sensors" / "lidar"
    files = [f for f in lidar.glob("*.feather") if f.stem.isdigit()]
    if not files:
        raise SequenceError(lidar, "holds no <timestamp_ns>.feather sweeps")
    ns = np.array([int(f.stem) for f in files], dtype=np.int64)
    order = np.argsort(ns, kind="stable")
    ns = ns[order]
    files = [files[k] for k in order]
    poses: list[np.ndarray | None] = [None] * len(files)
    notes: list[str] = []
    pose_file = root / "city_SE3_egovehicle.feather"
    if pose_file.is_file():
        pose_ns, T = read_av2_poses(pose_file)
        k = np.clip(np.searchsorted(pose_ns, ns), 0, len(pose_ns) - 1)
        hit = pose_ns[k] == ns
        poses = [T[k[i]] if hit[i] else None for i in range(len(files))]
        if not hit.all():
            notes.append(f"{int((~hit).sum())} of {len(files)} sweeps have no pose at their exact timestamp")
    frames = [FrameRef(index=None, path=str(f), timestamp=int(t) * 1e-9, pose=P)
              for f, t, P in zip(files, ns, poses)]
    return FrameSequence(frames, format="argoverse2", root=root, scan_format="argoverse2", notes=notes)


def _nuscenes_sequence(root: Path) -> FrameSequence:
    """``*__<timestamp_us>.pcd.bin`` sweeps ordered by their timestamp; no poses (they live in JSON tables)."""
    files = [f for f in _list_scans(root) if _NUSCENES_NAME.search(f.name)]
    if not files:
        raise SequenceError(root, "holds no nuScenes sweeps named <scene>__LIDAR_TOP__<timestamp_us>.pcd.bin")
    us = np.array([int(_NUSCENES_NAME.search(f.name).group(1)) for f in files], dtype=np.int64)
    order = np.argsort(us, kind="stable")
    frames = [FrameRef(index=None, path=str(files[k]), timestamp=int(us[k]) * 1e-6) for k in order]
    tables = find_nuscenes_tables(root)
    if tables is None:
        notes = ("no nuScenes tables (v1.0-*/ego_pose.json, sample_data.json, calibrated_sensor.json) in this "
                 "folder or the three above it, so frames have no poses",)
    else:
        poses = read_nuscenes_lidar_poses(tables)
        frames = [dataclasses.replace(f, pose=poses.get(Path(f.path).name)) for f in frames]
        found = sum(f.pose is not None for f in frames)
        notes = (f"poses of {found} of {len(frames)} sweeps from the nuScenes tables in {tables} "
                 "(ego pose x lidar calibration)",)
    return FrameSequence(frames, format="nuscenes", root=root, scan_format="nuscenes", notes=notes)


def _folder_sequence(root: Path) -> FrameSequence:
    """Every scan file of one type, natural-sorted; frame numbers or timestamps from trailing digits."""
    files = _list_scans(root)
    if not files:
        raise SequenceError(root, f"holds no scan files (looked for {', '.join(SCAN_EXTENSIONS)})")
    kinds: dict[str, int] = {}
    for f in files:
        kinds[_scan_suffix(f.name)] = kinds.get(_scan_suffix(f.name), 0) + 1
    if len(kinds) > 1:
        listed = ", ".join(f"{k}: {v}" for k, v in sorted(kinds.items()))
        raise SequenceError(root, f"mixes scan file types ({listed}); keep one type per sequence folder")
    if ".npz" in kinds:
        multi = [f.name for f in files if npz_frame_keys(f)]
        if multi:
            raise SequenceError(
                root, f"holds {len(multi)} multi-frame .npz file(s) ({', '.join(multi[:3])}{', ...' if len(multi) > 3 else ''}); "
                "each is a sequence of its own sensor and frames of different files are never paired: "
                "import them with --format frames-npz (the folder imports each file as its own sequence)"
            )
    files.sort(key=lambda f: _natural_key(f.name))
    numbers = [_trailing_number(_strip_scan_suffix(f.name)) for f in files]
    notes: list[str] = []
    frames = [FrameRef(index=None, path=str(f)) for f in files]
    if all(v is not None for v in numbers):
        if len(set(numbers)) != len(numbers):
            notes.append("trailing numbers of the file names repeat, so frames have no frame numbers")
        elif all(v < _TIMESTAMP_FLOOR for v in numbers):
            order = np.argsort(numbers, kind="stable")
            frames = [FrameRef(index=numbers[k], path=str(files[k])) for k in order]
        elif all(v >= _TIMESTAMP_FLOOR for v in numbers):
            unit, scale = _stem_time_unit(min(numbers))
            order = np.argsort(numbers, kind="stable")
            frames = [FrameRef(index=None, path=str(files[k]), timestamp=numbers[k] * scale) for k in order]
            notes.append(f"file names end in large numbers, read as timestamps in {unit}")
    if all(f.timestamp is None for f in frames):
        stamps = _meta_json_timestamps(root, len(frames), notes)
        if stamps is not None:
            frames = [dataclasses.replace(f, timestamp=t) for f, t in zip(frames, stamps)]
    return FrameSequence(frames, format="folder", root=root, scan_format=None, notes=notes)


def _meta_json_timestamps(root: Path, n: int, notes: list[str]) -> list[float] | None:
    """Frame times from a pointcloudset ``meta.json`` (``"timestamps"``: one ISO date-time or number
    of seconds per frame, in file order), or None when there is none or it does not fit."""
    import json
    from datetime import datetime, timezone

    meta = root / "meta.json"
    if not meta.is_file():
        return None
    try:
        raw = json.loads(meta.read_text()).get("timestamps")
    except (OSError, ValueError, AttributeError):
        notes.append(f"{meta.name} is not a JSON object, so it gives no timestamps")
        return None
    if not isinstance(raw, list) or len(raw) != n:
        if raw is not None:
            notes.append(f"{meta.name} lists {len(raw) if isinstance(raw, list) else 'no list of'} timestamps "
                         f"for {n} frames; ignored")
        return None
    out = []
    for v in raw:
        try:
            if isinstance(v, (int, float)):
                out.append(float(v))
            else:
                t = datetime.fromisoformat(str(v))
                out.append((t if t.tzinfo else t.replace(tzinfo=timezone.utc)).timestamp())
        except ValueError:
            notes.append(f"{meta.name} timestamp {v!r} is not a date-time; timestamps ignored")
            return None
    notes.append(f"timestamps from {meta.name}" + ("" if any(isinstance(v, (int, float)) for v in raw)
                                                   else " (date-times without a zone read as UTC)"))
    return out


def _frames_npz_sequence(path: Path) -> FrameSequence:
    """A multi-frame npz; reads only the key list and the small per-frame arrays."""
    keys = npz_frame_keys(path)
    if not keys:
        raise SequenceError(path, "holds no frame arrays named xyz_0, xyz_1, ...")
    ks = sorted(int(_FRAME_KEY.match(k).group(1)) for k in keys)
    n = len(ks)
    notes: list[str] = []
    with np.load(path, allow_pickle=False) as z:
        files = set(z.files)
        index = list(ks)
        if "frame_id" in files:
            fid = np.asarray(z["frame_id"]).reshape(-1)
            if fid.size == n and len(set(fid.tolist())) == n:
                index = [int(v) for v in fid]
            else:
                notes.append(f"frame_id has {fid.size} entries for {n} frames (or repeats) and is ignored")
        stamps: np.ndarray | None = None
        if "frame_stamp_s" in files:
            stamps = np.asarray(z["frame_stamp_s"], dtype=np.float64).reshape(-1)
        elif "timestamps_ns" in files:
            raw = np.asarray(z["timestamps_ns"]).reshape(-1)
            if raw.size and np.all(raw == raw[0]):
                notes.append("timestamps_ns are all equal (unset), so frames have no timestamps")
            else:
                stamps = raw.astype(np.int64) * 1e-9
        if stamps is not None and stamps.size != n:
            notes.append(f"{stamps.size} timestamps for {n} frames; ignored")
            stamps = None
        poses = None
        for name in ("poses", "poses_kitti_3x4"):
            if name in files:
                poses = _as_pose_stack(np.asarray(z[name]), path, name)
                break
        if poses is not None and len(poses) != n:
            notes.append(f"{len(poses)} poses for {n} frames; ignored")
            poses = None
    frames = [
        FrameRef(index=index[p], path=str(path), key=f"xyz_{k}",
                 timestamp=None if stamps is None else float(stamps[p]),
                 pose=None if poses is None else poses[p])
        for p, k in enumerate(ks)
    ]
    return FrameSequence(frames, format="frames-npz", root=path, scan_format="npz", notes=notes)


def _load_npz_frame(path: str, key: str) -> Scan:
    """Read frame ``xyz_k`` of a multi-frame npz with its ``intensity_k``/``reflectivity_k`` and ``ring_k``."""
    k = key[len("xyz_"):]
    try:
        with np.load(path, allow_pickle=False) as z:
            if key not in z.files:
                raise ScanFormatError(path, f"has no frame array {key!r}")
            xyz = z[key]
            intensity = next((z[n] for n in (f"intensity_{k}", f"reflectivity_{k}") if n in z.files), None)
            ring = z[f"ring_{k}"] if f"ring_{k}" in z.files else None
    except (OSError, ValueError) as exc:
        if isinstance(exc, ScanFormatError):
            raise
        raise ScanFormatError(path, f"could not read frame {key!r} from this .npz: {exc}") from None
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ScanFormatError(path, f"frame array {key!r} has shape {xyz.shape}, expected (N, 3)")
    return scan_from_arrays(path, xyz[:, :3], intensity=intensity, ring=ring)


def npz_frame_keys(path: str | Path) -> list[str]:
    """The frame arrays (``xyz_0, xyz_1, ...``) of a multi-frame ``.npz``; [] for any other npz.
    Raises :class:`SequenceError` naming the file when it is not a readable npz."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return [k for k in z.files if _FRAME_KEY.match(k)]
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise SequenceError(path, f"is not a readable .npz file: {exc}") from None


def _as_pose_stack(P: np.ndarray, source: str | Path, what: str) -> np.ndarray:
    """(F,4,4), (F,3,4) or (F,12) row-major poses as (F,4,4) float64."""
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 2 and P.shape[1] == 12:
        P = P.reshape(-1, 3, 4)
    if P.ndim != 3 or P.shape[1:] not in ((3, 4), (4, 4)):
        raise SequenceError(source, f"{what} have shape {P.shape}; expected (F, 4, 4), (F, 3, 4) or (F, 12)")
    out = np.tile(np.eye(4), (P.shape[0], 1, 1))
    out[:, :3, :] = P[:, :3, :]
    return out


def _read_pose_source(poses: str | Path | np.ndarray, root: Path) -> np.ndarray:
    if isinstance(poses, np.ndarray):
        return _as_pose_stack(poses, root, "poses")
    p = Path(poses)
    if p.suffix.lower() == ".feather":
        return read_av2_poses(p)[1]
    return read_kitti_poses(p)


def _read_calib_source(calib: str | Path | np.ndarray) -> np.ndarray:
    if isinstance(calib, np.ndarray):
        C = np.asarray(calib, dtype=np.float64)
        if C.shape == (3, 4):
            C = np.vstack([C, [0.0, 0.0, 0.0, 1.0]])
        if C.shape != (4, 4):
            raise ValueError(f"calib must be a (4, 4) or (3, 4) array, got shape {C.shape}")
        return C
    return read_kitti_calib(calib)


def _read_times(times: str | Path | np.ndarray) -> np.ndarray:
    if isinstance(times, np.ndarray):
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        source: str | Path = "times"
    else:
        source = Path(times)
        if not source.is_file():
            raise FileNotFoundError(f"times file {source} does not exist")
        try:
            t = np.loadtxt(source, dtype=np.float64, ndmin=1).reshape(-1)
        except ValueError as exc:
            raise ScanFormatError(source, f"a times file holds one number (seconds) per line: {exc}") from None
    if not np.all(np.isfinite(t)):
        raise ScanFormatError(None if isinstance(source, str) else source, "times hold non-finite values")
    return t


def _rows_for(frames: Sequence[FrameRef], n_rows: int, source: str | Path, what: str) -> list[int]:
    """Row of a per-frame table for each frame: by frame number when all fit, else by position."""
    idx = [f.index for f in frames]
    if all(i is not None for i in idx) and max(idx) < n_rows and min(idx) >= 0:
        return list(idx)  # type: ignore[arg-type]
    if n_rows == len(frames):
        return list(range(len(frames)))
    top = max((i for i in idx if i is not None), default=None)
    need = f"frame number {top}" if top is not None else f"{len(frames)} frames"
    raise SequenceError(source, f"{what} have {n_rows} rows, which fits neither {need} nor the {len(frames)} frames by position")


def _list_scans(root: Path) -> list[Path]:
    exts = tuple(e.lower() for e in SCAN_EXTENSIONS)
    return [f for f in root.iterdir()
            if f.is_file() and f.name.lower().endswith(exts) and not _SIDECAR.match(f.name)]


def _scan_suffix(name: str) -> str:
    low = name.lower()
    return ".pcd.bin" if low.endswith(".pcd.bin") else Path(low).suffix


def _strip_scan_suffix(name: str) -> str:
    suffix = _scan_suffix(name)
    return name[: len(name) - len(suffix)] if suffix else name


def _natural_key(name: str) -> tuple:
    return tuple(int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name))


def _trailing_number(stem: str) -> int | None:
    m = re.search(r"(\d+)$", stem)
    return int(m.group(1)) if m else None


def _stem_time_unit(value: int) -> tuple[str, float]:
    """Guess the unit of a timestamp from its magnitude (s ~1e9, ms ~1e12, us ~1e15, ns ~1e18)."""
    if value >= 10**16:
        return "nanoseconds", 1e-9
    if value >= 10**13:
        return "microseconds", 1e-6
    if value >= 10**10:
        return "milliseconds", 1e-3
    return "seconds", 1.0
