"""Per-step preprocess times on the real pairs in ../shared/data, and ground precision / recall.

Run: ``.venv/bin/python benchmarks/preprocess_speed.py [--data PATH] [--repeat 3]``.

Pairs are read with numpy straight from their files. Ground references: Argoverse 2's map-based
``is_ground_0`` (av2-api pair, scan 1 only), the 3DSFLabelling authors' masks for their KITTI pair
(``ground1_mask`` / ``ground2_mask`` over ``pc*_raw``), and ``ground1`` / ``ground2`` of the ICP-Flow
demo. The ICP-Flow demo's points were exported with the ground already removed (its demo.py says
so) and its ground masks do not follow z, so its figures measure that mismatch, not the fit.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from sfl_core.preprocess import PREPROCESS_PRESETS, crop_mask, ground_mask, preprocess
from sfl_core.types import ScanPair

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def load_pairs(data: Path) -> list[tuple[str, str, ScanPair, np.ndarray | None, np.ndarray | None]]:
    """Return ``(name, preset, pair, ref_ground1 or None, ref_ground2 or None)`` for each pair found."""
    out = []
    path = data / "av2-api" / "derived" / "7fab2350_315966265259836000_pair.npz"
    if path.is_file():
        with np.load(path) as d:
            pair = ScanPair(pc1=d["pc1"], pc2=d["pc2"], flow=d["flow"], flow_kind="gt", name="av2-api 7fab2350")
            out.append((pair.name, "argoverse2", pair, d["is_ground_0"], None))
    path = data / "icp-flow" / "demo.npz"
    if path.is_file():
        with np.load(path) as d:
            pair = ScanPair(pc1=d["pc1"], pc2=d["pc2"], name="icp-flow demo")
            out.append((pair.name, "argoverse2", pair, d["ground1"] > 0.5, d["ground2"] > 0.5))
    folder = data / "3dsflabelling" / "lidarKITTI_Scene_Flow_Example" / "00_pair_0"
    if (folder / "pc1_raw.npy").is_file():
        pc1 = np.load(folder / "pc1_raw.npy").astype(np.float32)
        pc2 = np.load(folder / "pc2_raw.npy").astype(np.float32)
        pair = ScanPair(pc1=pc1, pc2=pc2, name="3dsfl KITTI 00_pair_0")
        out.append((pair.name, "kitti", pair, np.load(folder / "ground1_mask.npy"), np.load(folder / "ground2_mask.npy")))
    for stem in ("pair_000094_000095_egoflow", "pair_000198_000199_egoflow"):
        path = data / "kitti-odometry-00" / "derived" / f"{stem}.npz"
        if path.is_file():
            with np.load(path) as d:
                pc1 = np.ascontiguousarray(d["pc1"][:, :3], dtype=np.float32)
                pc2 = np.ascontiguousarray(d["pc2"][:, :3], dtype=np.float32)
                pair = ScanPair(pc1=pc1, pc2=pc2, name=f"kitti-odom-00 {stem[5:18]}")
            out.append((pair.name, "kitti", pair, None, None))
    return out


def precision_recall(pred: np.ndarray, ref: np.ndarray, region: np.ndarray) -> tuple[float, float]:
    tp = np.count_nonzero(pred & ref & region)
    return tp / max(np.count_nonzero(pred & region), 1), tp / max(np.count_nonzero(ref & region), 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    parser.add_argument("--repeat", type=int, default=3, help="runs per pair; the median time is printed")
    args = parser.parse_args()
    pairs = load_pairs(args.data)
    if not pairs:
        raise SystemExit(f"no pairs found under {args.data}")

    print("protocol: lidar frame as stored; ground fitted on all finite rows of each scan; crop box")
    print("max(|x|,|y|) < 35 m (kitti preset adds |z| < 35); 8192 points sampled per scan; normals")
    print("on all kept points (30 NN, oriented to the origin); times are seconds for both scans.\n")
    header = f"{'pair':<28}{'preset':<12}{'rows1':>8}{'kept1':>8}{'ground':>9}{'crop':>8}{'sample':>8}{'normals':>9}{'total':>8}"
    print(header)
    print("-" * len(header))
    for name, preset, pair, _, _ in pairs:
        runs = [preprocess(pair, preset) for _ in range(args.repeat)]
        med = {k: float(np.median([r.timings[k] for r in runs])) for k in runs[0].timings}
        kept = int(np.count_nonzero(runs[0].crop1 & ~runs[0].ground1))
        print(
            f"{name:<28}{preset:<12}{pair.pc1.shape[0]:>8}{kept:>8}{med['ground']:>9.3f}{med['crop']:>8.3f}"
            f"{med['sample']:>8.3f}{med['normals']:>9.3f}{sum(med.values()):>8.3f}"
        )

    print("\nground precision / recall of the default fit (sectors, 0.2 m) against the reference masks")
    header = f"{'pair':<28}{'scan':<6}{'ref':>7}{'P 35m':>8}{'R 35m':>8}{'P all':>8}{'R all':>8}{'P cut':>8}{'R cut':>8}{'ms':>7}"
    print(header)
    print("-" * len(header))
    for name, preset, pair, ref1, ref2 in pairs:
        cfg = PREPROCESS_PRESETS[preset]
        for k, pts, valid, ref in ((1, pair.pc1, pair.valid1, ref1), (2, pair.pc2, pair.valid2, ref2)):
            if ref is None:
                continue
            times = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                fit = ground_mask(pts, params=cfg.ground_params)
                times.append(time.perf_counter() - t)
            cut = ground_mask(pts, method="height", height_cut=cfg.height_cut)
            box = crop_mask(pts, limit=35.0) & valid
            p35, r35 = precision_recall(fit, ref, box)
            pall, rall = precision_recall(fit, ref, valid)
            pcut, rcut = precision_recall(cut, ref, box)
            print(
                f"{name:<28}{'pc' + str(k):<6}{int((ref & valid).sum()):>7}{p35:>8.3f}{r35:>8.3f}{pall:>8.3f}{rall:>8.3f}"
                f"{pcut:>8.3f}{rcut:>8.3f}{1e3 * float(np.median(times)):>7.0f}"
            )
    print("(P/R cut: the preset's height cut z <= height_cut, inside the 35 m box, for comparison)")


if __name__ == "__main__":
    main()
