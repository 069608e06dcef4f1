"""``sfl inspect`` and ``sfl formats``: human-readable summaries of what sfl's readers see."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _stats(points: np.ndarray, valid: np.ndarray) -> str:
    pts = points[valid]
    if len(pts) == 0:
        return "no finite points"
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    rng = np.linalg.norm(pts[:, :2], axis=1)
    return (f"x [{lo[0]:.1f}, {hi[0]:.1f}]  y [{lo[1]:.1f}, {hi[1]:.1f}]  z [{lo[2]:.1f}, {hi[2]:.1f}] m, "
            f"median range {np.median(rng):.1f} m")


def describe_scan(scan) -> str:
    """Summary lines of one :class:`sfl_core.types.Scan`."""
    lines = [f"scan {scan.path}", f"  rows {scan.n_points} ({scan.n_invalid} masked as non-finite), frame {scan.frame}",
             f"  {_stats(scan.points, scan.valid)}"]
    if scan.intensity is not None:
        lines.append(f"  intensity [{np.nanmin(scan.intensity):.3g}, {np.nanmax(scan.intensity):.3g}]")
    if scan.timestamp is not None:
        lines.append(f"  timestamp {scan.timestamp:.6f} s")
    lines += [f"  note: {n}" for n in scan.notes]
    return "\n".join(lines)


def describe_pair(pair) -> str:
    """Summary lines of one :class:`sfl_core.types.ScanPair`, with the NN sanity check when flow exists."""
    from scipy.spatial import cKDTree

    lines = [f"pair {pair.name or '(unnamed)'}  frame {pair.frame}  flow {pair.flow_kind}",
             f"  pc1 rows {len(pair.pc1)} ({int((~pair.valid1).sum())} invalid), pc2 rows {len(pair.pc2)} "
             f"({int((~pair.valid2).sum())} invalid)",
             f"  pc1 {_stats(pair.pc1, pair.valid1)}"]
    for name in ("ground1", "ground2", "dynamic"):
        arr = getattr(pair, name)
        if arr is not None:
            lines.append(f"  {name}: {int(arr.sum())} points")
    if pair.classes is not None:
        fg = pair.classes >= 0
        lines.append(f"  classes: {int(fg.sum())} foreground points, {len(np.unique(pair.classes[fg]))} classes")
    if pair.ego_T is not None:
        t = pair.ego_T[:3, 3]
        yaw = np.degrees(np.arctan2(pair.ego_T[1, 0], pair.ego_T[0, 0]))
        lines.append(f"  ego_T: translation {np.linalg.norm(t):.3f} m, yaw {yaw:.2f} deg")
    if pair.flow is not None:
        v1 = pair.valid1 & np.isfinite(pair.flow).all(axis=1)
        tree = cKDTree(pair.pc2[pair.valid2])
        d0 = tree.query(pair.pc1[v1], workers=-1)[0]
        d1 = tree.query(pair.pc1[v1] + pair.flow[v1], workers=-1)[0]
        lines.append(f"  median NN distance to pc2: {np.median(d0):.3f} m without flow, {np.median(d1):.3f} m with flow")
    lines += [f"  source: {s}" for s in pair.source]
    lines += [f"  note: {n}" for n in pair.notes]
    return "\n".join(lines)


def describe_sequence(seq) -> str:
    """Summary lines of a :class:`sfl_core.io.FrameSequence` and the pairs it forms."""
    from sfl_core.io import consecutive_pairs

    pairs, skipped = consecutive_pairs(seq)
    with_pose = sum(ref.pose is not None for ref in seq.frames)
    lines = [f"sequence {seq.root}  format {seq.format}  frames {len(seq)}  pairs {len(pairs)}  "
             f"poses {with_pose} of {len(seq)}"]
    for ref in seq.frames[:3]:
        lines.append(f"  frame {ref.index}: {ref.path}" + (f" [{ref.key}]" if ref.key else "")
                     + (f"  t={ref.timestamp:.3f}" if ref.timestamp is not None else ""))
    if len(seq) > 3:
        lines.append("  ...")
    lines += [f"  not a pair: {getattr(s, 'gap_reason', s)}" for s in skipped[:10]]
    lines += [f"  note: {n}" for n in seq.notes]
    return "\n".join(lines)


def describe(path: str | Path, *, kind: str = "auto", frame: str | None = None, key: str | None = None) -> str:
    """Load ``path`` as a scan, pair or sequence (``kind``) and return a summary.

    frame: the frame the file is in (``None``: the format's own; scans default to lidar).
    key: the array to read from an ``.npz`` scan (or the frame ``xyz_<k>`` of a multi-frame npz).
    """
    scan_frame = frame or "lidar"
    from sfl_core.errors import ScanFormatError, SequenceError
    from sfl_core.io import is_scan_file, load_pair, load_scan, load_sequence
    from sfl_core.io.sequence import load_frame, npz_frame_keys

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if key is not None:
        if not (path.is_file() and path.name.lower().endswith(".npz")):
            raise ScanFormatError(path, "--key reads an array of an .npz file, and this is not one")
        return describe_scan(load_frame(path, format="npz", key=key))
    if kind == "scan":
        return describe_scan(load_scan(path, frame=scan_frame))
    if kind == "pair":
        return describe_pair(load_pair(path, frame=frame))
    if kind == "sequence":
        return describe_sequence(load_sequence(path))
    if path.is_file():
        if path.suffix == ".npz" and npz_frame_keys(path):
            return describe_sequence(load_sequence(path, format="frames-npz"))
        if path.suffix == ".npz":
            try:
                return describe_pair(load_pair(path, frame=frame))
            except ScanFormatError:
                pass
        if not is_scan_file(path):
            raise ScanFormatError(path, "is not a known scan or pair file")
        return describe_scan(load_scan(path, frame=scan_frame))
    try:
        return describe_pair(load_pair(path, frame=frame))
    except ScanFormatError:
        pass
    try:
        return describe_sequence(load_sequence(path))
    except SequenceError as exc:
        raise SequenceError(path, f"is neither a pair folder nor a sequence of scans ({exc.problem})") from None


def formats_table() -> str:
    """The formats sfl reads, one per line."""
    return "\n".join([
        "scans (sfl inspect FILE, --frame camera to convert camera-frame files):",
        "  kitti       .bin       (N,4) float32 x y z reflectance",
        "  nuscenes    .pcd.bin   (N,5) float32 x y z intensity ring",
        "  argoverse2  .feather   Argoverse 2 sweep: x y z intensity laser_number offset_ns",
        "  npy / npz   .npy .npz  (N,>=3) arrays; npz by key (points, xyz, pc, ...)",
        "  pcd / ply   .pcd .ply  via open3d",
        "  xyz         .xyz .txt  whitespace columns x y z [intensity]",
        "  parquet     .parquet   columns x y z [intensity | i] (pointcloudset part files)",
        "sequences (sfl import --format ...): kitti (velodyne/*.bin [+poses.txt or poses/*.txt, calib.txt",
        "  or */calib*.txt, times.txt]), argoverse2 (sensors/lidar/*.feather [+city_SE3_egovehicle.feather,",
        "  flow_labels.feather]), nuscenes sweeps [+ v1.0-* tables above them for the poses], folder (any",
        "  folder of scans of one type, sorted by name;",
        "  --key picks the array of .npz scans; meta.json timestamps), frames-npz (a multi-frame npz",
        "  xyz_0, xyz_1, ... [+poses_kitti_3x4], or a folder of them: each file its own sequence)",
        "pairs: canonical npz (ground truth), Argoverse 2 log with flow_labels.feather (ground truth),",
        "  ZeroFlow/ICP-Flow demo npz (ground truth), KITTI derived egoflow npz (ego-only flow),",
        "  DDF-loss .xyz triple (ground truth, camera frame), 3DSFLabelling example folders (pseudo-labels)",
        "auto (the default): any of these from its content; a dataset root is searched for them",
        "labeller preset by the data's frame: argoverse2 for AV2 vehicle-frame data (.feather sweeps, AV2",
        "  logs and pair npz, ZeroFlow export), nuscenes for .pcd.bin sweeps, kitti (sensor frame) otherwise",
    ])
