"""Import (registration only, no optimisation) of 1,000 KITTI-sized scans into a fresh project.

A KITTI-format sequence folder of ``--frames`` scans is built in a temporary folder: symbolic links
to one real 122k-point KITTI scan from ``../shared/data`` when it is there (a synthetic 122k-point
scan otherwise), or real copies with ``--copies`` (about 2 GB). The import hashes every scan
(sha256), pairs consecutive frames and writes the rows. Prints seconds and scans per second.

    .venv/bin/python benchmarks/store_import.py [--frames 1000] [--copies]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from app.importer import import_source
from app.store import Store

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-odometry-00" / "velodyne" / "000094.bin"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--copies", action="store_true", help="copy the scan instead of linking it")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        velo = tmp / "seq" / "velodyne"
        velo.mkdir(parents=True)
        if SHARED.is_file():
            scan, what = SHARED, f"real KITTI scan {SHARED.name}"
        else:
            rng = np.random.default_rng(0)
            scan = tmp / "scan.bin"
            rng.normal(0, 20, (122_000, 4)).astype(np.float32).tofile(scan)
            what = "synthetic 122k-point scan"
        n_points = scan.stat().st_size // 16
        for i in range(args.frames):
            dst = velo / f"{i:06d}.bin"
            if args.copies:
                shutil.copyfile(scan, dst)
            else:
                dst.symlink_to(scan)
        with Store.create(tmp / "proj") as store:
            t0 = time.perf_counter()
            report = import_source(store, tmp / "seq", "kitti")
            dt = time.perf_counter() - t0
            t1 = time.perf_counter()
            again = import_source(store, tmp / "seq", "kitti")
            dt_again = time.perf_counter() - t1
        mode = "copies" if args.copies else "links to one file (page cache warm)"
        print(f"import of {args.frames} KITTI scans ({what}, {n_points} points, {mode}):")
        print(f"  first import  {dt:.2f} s ({args.frames / dt:.0f} scans/s), {report.pairs_added} pairs, "
              f"{report.frames_added} frames")
        print(f"  re-import     {dt_again:.2f} s ({again.pairs_kept} pairs kept, {again.pairs_added} added)")


if __name__ == "__main__":
    main()
