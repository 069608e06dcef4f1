"""Time ``load_scan`` on every single-scan file under the shared data folder.

Usage: ``python benchmarks/io_load_times.py [DATA_DIR] [--repeats 3]``. ``DATA_DIR`` defaults to
``shared/data`` beside the repository checkout. Prints one row per file: path, rows, masked rows
and the median wall time of the repeats (the first, cold read is timed too, as a separate column).

Which files count as single scans: every ``.bin`` and ``.pcd.bin``, ``.feather`` sweeps under a
``sensors/lidar`` folder, ``.npy`` / ``.xyz`` / ``.txt`` files whose name starts with ``pc`` or
``test_pc`` (point arrays, not masks, normals, flows or poses), and ``.pcd`` / ``.ply`` files.
"""

from __future__ import annotations

import argparse
import re
import statistics
import time
from pathlib import Path

from sfl_core.io.scan import detect_scan_format, is_scan_file, load_scan

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
_POINT_ARRAY = re.compile(r"^(test_)?pc\d*(_raw|_ego)?$")

# Files known to be in the camera frame (see shared/data/README.md).
CAMERA_FRAME_DIRS = ("ddf-loss",)


def is_single_scan(path: Path) -> bool:
    """True for files that hold one scan (by the rules in the module docstring)."""
    if not is_scan_file(path):
        return False
    fmt = detect_scan_format(path)
    if fmt in ("kitti", "nuscenes", "pcd", "ply"):
        return True
    if fmt == "argoverse2":
        return path.parent.name == "lidar" and path.parent.parent.name == "sensors"
    if fmt in ("npy", "xyz"):
        return bool(_POINT_ARRAY.match(path.name.split(".")[0]))
    return False


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA, help="data folder to scan")
    parser.add_argument("--repeats", type=int, default=3, help="timed reads per file (median reported)")
    args = parser.parse_args()
    if not args.data.is_dir():
        raise SystemExit(f"{args.data}: data folder does not exist")

    files = sorted(p for p in args.data.rglob("*") if p.is_file() and is_single_scan(p))
    width = max((len(str(p.relative_to(args.data))) for p in files), default=10)
    print(f"{'file':<{width}}  {'format':>10}  {'rows':>8}  {'masked':>6}  {'cold s':>8}  {'median s':>8}")
    total = 0.0
    for p in files:
        frame = "camera" if p.relative_to(args.data).parts[0] in CAMERA_FRAME_DIRS else "lidar"
        t0 = time.perf_counter()
        scan = load_scan(p, frame=frame)
        cold = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            load_scan(p, frame=frame)
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        total += med
        rel = str(p.relative_to(args.data))
        print(f"{rel:<{width}}  {detect_scan_format(p):>10}  {scan.n_points:>8}  {scan.n_invalid:>6}  "
              f"{cold:>8.4f}  {med:>8.4f}")
    print(f"{len(files)} files, sum of medians {total:.3f} s")
    print()
    pair_and_sequence_times(args.data, args.repeats)


PAIRS = (
    "av2-api/7fab2350-7eaf-3b7e-a39d-6937a4c1bede",
    "av2-api/derived/7fab2350_315966265259836000_pair.npz",
    "icp-flow/demo.npz",
    "kitti-odometry-00/derived/pair_000094_000095_egoflow.npz",
    "kitti-odometry-00/derived/pair_000198_000199_egoflow.npz",
    "ddf-loss",
    "3dsflabelling/Argoverse_Scene_Flow_Example/315986786560354000",
    "3dsflabelling/lidarKITTI_Scene_Flow_Example/00_pair_0",
    "3dsflabelling/nuScenes_Scene_Flow_Example/n008-2018-08-30-15-31-50-0400__LIDAR_TOP__1535657659698499",
)
SEQUENCES = (
    "kitti-odometry-00",
    "av2-api/7fab2350-7eaf-3b7e-a39d-6937a4c1bede",
    "kitti-raw-0002/derived",
    "ouster-sdk/derived/OS-1-128_v2.3.0_1024x10_lb_n3_frames.npz",
    "ouster-sdk/derived/osf_fw_3.2_10scans_frames.npz",
    "veloview/derived/monterey-first-100-packets_frames.npz",
    "veloview/derived/vlp-16-test-90deg-1-50-frames_frames.npz",
)


def _timed(fn, repeats: int):
    """``(last result, median seconds)`` of ``repeats`` calls of ``fn``."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def pair_and_sequence_times(data: Path, repeats: int) -> None:
    """Median load time of every real pair (adapters) and of every sequence (index + first frame)."""
    from sfl_core.io import load_pair, load_sequence

    rows = []
    for rel in PAIRS:
        path = data / rel
        if not path.exists():
            continue
        pair, t = _timed(lambda: load_pair(path), repeats)
        rows.append(("pair", rel, f"{len(pair.pc1)}/{len(pair.pc2)} rows, flow {pair.flow_kind}", t))
    kw = {
        "kitti-odometry-00": {"poses": data / "kitti-odometry-00/poses/KITTI_00_gt.txt",
                              "calib": data / "kitti-odometry-00/derived/calib_Tr_velo_to_cam0_seq00.txt"},
    }
    for rel in SEQUENCES:
        path = data / rel
        if not path.exists():
            continue
        def load_first(path=path, rel=rel):
            seq = load_sequence(path, **kw.get(rel, {}))
            seq.load(0)
            return seq

        seq, t = _timed(load_first, repeats)
        rows.append(("sequence", rel, f"{len(seq)} frames, {len(seq.pairs())} pairs", t))
    width = max(len(r[1]) for r in rows) if rows else 10
    print(f"{'kind':<9}{'path':<{width}}  {'median s':>8}  what")
    for kind, rel, what, t in rows:
        print(f"{kind:<9}{rel:<{width}}  {t:>8.4f}  {what}")


if __name__ == "__main__":
    main()
