"""Export throughput: samples per second written by ``sfl export`` (npz and kitti-sf).

Labels ``--pairs`` synthetic pairs (``--scene`` preset, labeller ``--preset``, in this process),
accepts them, then exports ``--variants`` augmented samples per pair at ``--points`` points, in
both formats, and once more from the manifest (checked to be bit-identical).

    .venv/bin/python benchmarks/store_export.py [--pairs 8] [--variants 4] [--points 8192]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from store_label_throughput import synthetic_project

from app.batch import label_project
from app.export import ExportOptions, export_from_manifest, export_project
from app.store import PairFilter


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--variants", type=int, default=4)
    ap.add_argument("--points", type=int, default=8192)
    ap.add_argument("--scene", default="default")
    ap.add_argument("--preset", default="argoverse2")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        with synthetic_project(tmp / "proj", tmp / "src", args.pairs, args.scene, args.preset) as store:
            t = time.perf_counter()
            label = label_project(store, engine="inline")
            print(f"labelled {label.done} '{args.scene}' pairs ({args.preset}) in {time.perf_counter() - t:.1f} s")
            store.reviews.add([p["id"] for p in store.pairs.select(PairFilter(status="labelled"))], "accept", reviewer="bench")
            for fmt in ("npz", "kitti-sf"):
                opts = ExportOptions(variants=args.variants, points=args.points, format=fmt)
                r = export_project(store, tmp / f"out-{fmt}", opts)
                size = sum(p.stat().st_size for p in (tmp / f"out-{fmt}").rglob("*") if p.is_file()) / 2**20
                print(f"  {fmt:<9} {r.n_samples} samples ({args.points} points) in {r.seconds:.2f} s: "
                      f"{r.samples_per_s:.1f} samples/s, {size:.1f} MiB")
            again = export_from_manifest(tmp / "out-npz" / "manifest.json", tmp / "again")
            same = all((tmp / "again" / p.name).read_bytes() == p.read_bytes() for p in (tmp / "out-npz").iterdir())
            print(f"  regenerated from the manifest in {again.seconds:.2f} s, bit-identical: {same}")


if __name__ == "__main__":
    main()
