"""Accuracy of ``sfl estimate`` on every ground-truth pair in ../shared/data and on synthetic scenes.

    .venv/bin/python benchmarks/real_pairs.py [--preset-av2 argoverse2] [--preset-kitti kitti]
        [--synthetic-seeds 10] [--only av2,icp,kitti94,kitti198,ddf,synthetic]

Protocol (printed with the table): the whole source scan goes in (ground included) and sfl fits
its own ground; the flow is scored on |x| < 35 and |y| < 35 (sensor frame), not ground (the pair's
reference ground: AV2 ``is_ground_0``, ICP-Flow ``ground1``, KITTI z <= -1.4, synthetic exact), the
real second scan as target. Baselines: zero flow, Open3D point-to-plane ICP ego only (non-ground
points in the box, from the identity), and for the ICP-Flow demo pair that method's own
``est_flow``. Hyper-parameters are per dataset preset; the ICP-Flow demo pair and KITTI 198-199
are held out from tuning.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"


def icp_ego_flow(pair, ground1, ground2) -> np.ndarray:
    """Flow of Open3D point-to-plane ICP (ego only) from the identity, non-ground points in the box."""
    import open3d as o3d

    from sfl_core.frames import apply_transform

    def cloud(p, keep):
        keep = keep & np.isfinite(p).all(1) & (np.abs(p[:, 0]) < 35) & (np.abs(p[:, 1]) < 35)
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[keep].astype(np.float64)))

    src, tgt = cloud(pair.pc1, ~ground1), cloud(pair.pc2, ~ground2)
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    reg = o3d.pipelines.registration
    T = reg.registration_icp(src, tgt, 1.0, np.eye(4), reg.TransformationEstimationPointToPlane(),
                             reg.ICPConvergenceCriteria(max_iteration=50)).transformation
    p = pair.pc1.astype(np.float64)
    return (apply_transform(T, p) - p).astype(np.float32)


def load_cases(only: set[str], n_synth: int):
    """(name, pair, reference ground1, ground2, preset, held_out) for every available case."""
    from sfl_core.io import load_pair, load_peer_flow
    from sfl_core.synthetic import simulate_pair

    cases = []
    if "av2" in only and (DATA / "av2-api").is_dir():
        p = load_pair(DATA / "av2-api" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede")
        cases.append(("av2-api 7fab2350", p, p.ground1, None, "argoverse2", False, None))
    if "icp" in only and (DATA / "icp-flow" / "demo.npz").is_file():
        p = load_pair(DATA / "icp-flow" / "demo.npz")
        cases.append(("icp-flow demo", p, p.ground1, p.ground2, "argoverse2", True,
                      load_peer_flow(DATA / "icp-flow" / "demo.npz")))
    for key, stem, held in (("kitti94", "pair_000094_000095", False), ("kitti198", "pair_000198_000199", True)):
        f = DATA / "kitti-odometry-00" / "derived" / f"{stem}_egoflow.npz"
        if key in only and f.is_file():
            p = load_pair(f)
            cases.append((f"kitti-00 {stem[5:]}", p, p.pc1[:, 2] <= -1.4, p.pc2[:, 2] <= -1.4, "kitti", held, None))
    if "ddf" in only and (DATA / "ddf-loss").is_dir():
        p = load_pair(DATA / "ddf-loss")
        cases.append(("ddf-loss stereo (camera)", p, np.zeros(len(p.pc1), bool), np.zeros(len(p.pc2), bool),
                      "kitti", True, None))
    if "synthetic" in only:
        for s in range(n_synth):
            sim = simulate_pair("benchmark", seed=s)
            cases.append((f"synthetic benchmark s{s}", sim, sim.pair.ground1, sim.pair.ground2, "kitti", False, None))
    return cases


def vehicles_found(sim, fit, mask) -> tuple[int, int]:
    """(found, total) moving vehicles: >= 70 % of their scored points in one kept box and EPE < 0.10."""
    from sfl_core.synthetic.scene import CLASS_CAR, CLASS_TRUCK

    pair = sim.pair
    found = total = 0
    for k in np.flatnonzero(sim.moving):
        if sim.object_classes[k] not in (CLASS_CAR, CLASS_TRUCK):
            continue
        rows = mask & (pair.instances == sim.instance_ids[k])
        if rows.sum() < 30:
            continue
        total += 1
        boxes = fit.point_box[rows]
        share = np.bincount(boxes[boxes >= 0]).max() / rows.sum() if (boxes >= 0).any() else 0.0
        epe = np.linalg.norm(fit.flow[rows] - pair.flow[rows], axis=1).mean()
        found += int(share >= 0.7 and epe < 0.10)
    return found, total


def main() -> None:
    import torch

    from sfl_core.metrics import evaluation_mask, format_metrics_table, scene_flow_metrics
    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import SyntheticPair

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset-av2", default="argoverse2")
    ap.add_argument("--preset-kitti", default="kitti")
    ap.add_argument("--synthetic-seeds", type=int, default=10)
    ap.add_argument("--only", default="av2,icp,kitti94,kitti198,ddf,synthetic")
    ap.add_argument("--no-baselines", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    only = set(args.only.split(","))
    presets = {"argoverse2": args.preset_av2, "kitti": args.preset_kitti}

    rows, synth, found_total = [], [], [0, 0]
    times = []
    for name, obj, g1, g2, preset, held, peer in load_cases(only, args.synthetic_seeds):
        sim = obj if isinstance(obj, SyntheticPair) else None
        pair = sim.pair if sim else obj
        mask = evaluation_mask(pair.pc1, ground=g1) & pair.valid1
        kw = {"mask": mask, "dynamic": pair.dynamic, "classes": pair.classes}
        t = time.perf_counter()
        fit = estimate(pair, presets[preset])
        dt = time.perf_counter() - t
        times.append(dt)
        m = scene_flow_metrics(fit.flow, pair.flow, **kw)
        tag = f"{name}{' (held out)' if held else ''}"
        if sim is not None:
            synth.append(m)
            f, tot = vehicles_found(sim, fit, mask)
            found_total[0] += f
            found_total[1] += tot
            continue
        if not args.no_baselines:
            rows.append((f"{tag} | zero flow", scene_flow_metrics(np.zeros_like(pair.flow), pair.flow, **kw)))
            gg2 = g2 if g2 is not None else np.zeros(len(pair.pc2), bool)
            rows.append((f"{tag} | ICP ego", scene_flow_metrics(icp_ego_flow(pair, g1, gg2), pair.flow, **kw)))
        if peer is not None:
            rows.append((f"{tag} | ICP-Flow est_flow", scene_flow_metrics(peer, pair.flow, **kw)))
        m["time_s"] = dt
        rows.append((f"{tag} | sfl [{presets[preset]}] {dt:.1f}s kept {fit.n_kept}", m))

    print("protocol: whole source scan in; scored on |x|<35, |y|<35, non-ground (reference ground), "
          "real second scan as target; EPE in metres")
    if rows:
        print(format_metrics_table(rows))
    if synth:
        mean = {k: float(np.nanmean([s[k] for s in synth])) for k in synth[0]}
        print()
        print(format_metrics_table([(f"synthetic benchmark, mean of {len(synth)} seeds [{presets['kitti']}]", mean)]))
        print(f"moving vehicles found: {found_total[0]} / {found_total[1]}"
              f" ({100 * found_total[0] / max(found_total[1], 1):.0f} %)")
    if times:
        print(f"sfl time per pair: median {np.median(times):.2f} s, max {np.max(times):.2f} s (torch threads 1)")


if __name__ == "__main__":
    main()
