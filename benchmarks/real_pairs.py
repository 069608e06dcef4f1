"""Accuracy of ``sfl estimate`` on every ground-truth pair in ../shared/data and on synthetic scenes,
with the Argoverse 2 challenge metric (mean dynamic normalised EPE per class, three-way EPE).

    .venv/bin/python benchmarks/real_pairs.py [--preset-av2 argoverse2] [--preset-kitti kitti]
        [--synthetic-seeds 10] [--urban-seeds 10] [--seed-offset 0] [--points 8192|all]
        [--only av2,icp,kitti94,kitti198,ddf,synthetic,urban,urban-spin] [--ego estimate|poses|poses-init]
        [--next-scan]

Protocol (printed with the table): the whole source scan goes in (ground included) and sfl fits
its own ground; the flow is scored on |x| < 35 and |y| < 35 (sensor frame), not ground (the pair's
reference ground: AV2 ``is_ground_0``, ICP-Flow ``ground1``, KITTI z <= -1.4, synthetic exact), the
real second scan as target. The challenge metric is ego-compensated with each pair's ground-truth
ego motion and pools the synthetic seeds point by point. Baselines: zero flow, Open3D
point-to-plane ICP ego only (non-ground points in the box, from the identity), and for the
ICP-Flow demo pair that method's own ``est_flow``. Hyper-parameters are per dataset preset; the
ICP-Flow demo pair and KITTI 198-199 are held out from tuning, and ``--seed-offset 10`` scores
synthetic seeds the tuning never saw; ``urban-spin`` (not run unless named in ``--only``) is
``urban`` scanned by two spinning lidars half a turn apart, each row with its capture time, as
Argoverse 2 sweeps are. ``--points all`` fits on every non-ground row. ``--ego poses`` holds each
pair's own ego motion (the AV2 challenge's convention: its ground truth and its ego compensation
use the log's poses; on the KITTI pairs, whose flow is ego-only, it scores nothing). The last
lines count false movers per case (scored rows that stand, moved more than 5 cm beyond the ego
motion) and the moving vehicles found on the synthetic scenes. ``--next-scan`` gives the synthetic
scenes' labeller the scan after the pair too (scan 3, everything moving on at its speed; the real
pairs here have no third scan and are labelled as without it).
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


def load_cases(only: set[str], n_synth: int, *, n_urban: int = 0, seed_offset: int = 0):
    """(name, pair or SyntheticPair, reference ground1, ground2, preset, held_out, peer flow) for
    every available case; synthetic ``benchmark`` seeds ``seed_offset .. + n_synth`` and ``urban``
    (and ``urban-spin``) seeds ``seed_offset .. + n_urban``."""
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
    for preset, n in (("benchmark", n_synth if "synthetic" in only else 0), ("urban", n_urban if "urban" in only else 0),
                      ("urban-spin", n_urban if "urban-spin" in only else 0)):
        for s in range(seed_offset, seed_offset + n):
            sim = simulate_pair(preset, seed=s)
            cases.append((f"synthetic {preset} s{s}", sim, sim.pair.ground1, sim.pair.ground2, "kitti",
                          seed_offset > 0, None))
    return cases


def false_movers(pair, fit, mask) -> int | None:
    """Scored rows that stand yet the fit moves by more than 5 cm beyond the ego motion (with
    per-row dynamic truth), or more than 5 cm off an ego-only flow; None without either."""
    far = None
    if pair.dynamic is not None and pair.ego_flow is not None:
        far = (np.linalg.norm(fit.flow - pair.ego_flow, axis=1) > 0.05) & mask & ~pair.dynamic
    elif pair.flow_kind == "ego-only":
        far = (np.linalg.norm(fit.flow - pair.flow, axis=1) > 0.05) & mask
    return None if far is None else int(far.sum())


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


CHALLENGE_COLUMNS = (("mDyn", "mdyn"), ("CAR", "dyn_car"), ("OTHER_V", "dyn_other_vehicles"),
                     ("PED", "dyn_pedestrian"), ("VRU", "dyn_wheeled_vru"), ("FD", "epe_fg_dynamic"),
                     ("FS", "epe_fg_static"), ("BS", "epe_bg_static"))


def challenge_table(rows: list[tuple[str, dict]]) -> str:
    """The challenge metric's columns of ``[(name, scene_flow_metrics dict)]`` as a text table."""
    width, name_w = 9, max([4] + [len(n) for n, _ in rows])
    lines = ["name".ljust(name_w) + "".join(t.rjust(width) for t, _ in CHALLENGE_COLUMNS)]
    lines.append("-" * len(lines[0]))
    for name, m in rows:
        cells = ["-" if m.get(k) is None or not np.isfinite(m[k]) else f"{m[k]:.3f}" for _, k in CHALLENGE_COLUMNS]
        lines.append(name.ljust(name_w) + "".join(c.rjust(width) for c in cells))
    return "\n".join(lines)


def pooled(tables) -> dict:
    """scene_flow_metrics-style keys of the challenge metric over pooled (bucketed, three-way) tables."""
    from functools import reduce
    from operator import add

    from sfl_core.metrics import summarise

    r = summarise(reduce(add, (t[0] for t in tables)), reduce(add, (t[1] for t in tables)))
    out = {"mdyn": r["mdyn"], "epe_fg_dynamic": r["threeway"]["fd"], "epe_fg_static": r["threeway"]["fs"],
           "epe_bg_static": r["threeway"]["bs"]}
    out.update({f"dyn_{k.lower()}": v["dynamic"] for k, v in r["classes"].items()})
    return out


def main() -> None:
    import dataclasses

    import torch

    from sfl_core.labeller.config import resolve_labeller_config
    from sfl_core.metrics import bucketed_epe, evaluation_mask, format_metrics_table, scene_flow_metrics, threeway_table
    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import SyntheticPair

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset-av2", default="argoverse2")
    ap.add_argument("--preset-kitti", default="kitti")
    ap.add_argument("--synthetic-seeds", type=int, default=10)
    ap.add_argument("--urban-seeds", type=int, default=10)
    ap.add_argument("--seed-offset", type=int, default=0, help="first synthetic seed (10: seeds the tuning never saw)")
    ap.add_argument("--points", default="preset", help="points sampled per scan: the preset's, a number, or all")
    ap.add_argument("--only", default="av2,icp,kitti94,kitti198,ddf,synthetic,urban")
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--ego", default="estimate", choices=("estimate", "poses", "poses-init"),
                    help="what each pair's own ego_T is worth (estimate: ignored, the scans alone; poses: held, "
                         "the convention of the AV2 challenge, which hands methods the poses)")
    ap.add_argument("--next-scan", action="store_true",
                    help="give the synthetic scenes' labeller the scan after the pair (slow movers)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    only = set(args.only.split(","))
    configs = {}
    for key, name in (("argoverse2", args.preset_av2), ("kitti", args.preset_kitti)):
        cfg = resolve_labeller_config(name)
        cfg = dataclasses.replace(cfg, ego_mode=args.ego)
        if args.points != "preset":
            n = None if args.points == "all" else int(args.points)
            cfg = dataclasses.replace(cfg, preprocess=dataclasses.replace(cfg.preprocess, n_points=n))
        configs[key] = (name, cfg)

    rows, challenge_rows, synth, times = [], [], {}, []
    found_total, false_rows = {}, {}
    for name, obj, g1, g2, preset, held, peer in load_cases(only, args.synthetic_seeds, n_urban=args.urban_seeds,
                                                             seed_offset=args.seed_offset):
        sim = obj if isinstance(obj, SyntheticPair) else None
        pair = sim.pair if sim else obj
        mask = evaluation_mask(pair.pc1, ground=g1) & pair.valid1
        ego = pair.ego_flow if pair.classes is not None else None
        kw = {"mask": mask, "dynamic": pair.dynamic, "classes": pair.classes, "ego_flow": ego}
        label, cfg = configs[preset]
        t = time.perf_counter()
        nxt, nxt_ego = None, None
        if sim is not None and args.next_scan:
            nxt, nxt_ego = sim.next_scan(), np.linalg.inv(sim.layout.pose3) @ sim.layout.pose1
        fit = estimate(pair, cfg, pose_ego=None if args.ego == "estimate" else pair.ego_T, next_scan=nxt,
                       next_pose_ego=None if args.ego == "estimate" else nxt_ego)
        dt = time.perf_counter() - t
        times.append(dt)
        m = scene_flow_metrics(fit.flow, pair.flow, **kw)
        n_false = false_movers(pair, fit, mask)
        if n_false is not None:
            key = f"synthetic {name.split()[1]}" if sim is not None else name
            false_rows[key] = false_rows.get(key, 0) + n_false
        # Ego-only flow is right on the static world only: its rows are an "ego EPE", never ground truth.
        kind_note = {"ego-only": " [ego-only flow: ego EPE]", "pseudo": " [pseudo-labels: pseudo EPE]"}.get(pair.flow_kind, "")
        tag = f"{name}{' (held out)' if held else ''}{kind_note}"
        if sim is not None:
            kind = name.split()[1]
            tables = (bucketed_epe(fit.flow, pair.flow, pair.classes, ego_flow=ego, mask=mask),
                      threeway_table(fit.flow, pair.flow, pair.classes, ego_flow=ego, mask=mask))
            synth.setdefault(kind, []).append((m, tables))
            f, tot = vehicles_found(sim, fit, mask)
            found_total[kind] = [a + b for a, b in zip(found_total.get(kind, [0, 0]), (f, tot))]
            continue
        if not args.no_baselines:
            zero = scene_flow_metrics(np.zeros_like(pair.flow), pair.flow, **kw)
            gg2 = g2 if g2 is not None else np.zeros(len(pair.pc2), bool)
            icp = scene_flow_metrics(icp_ego_flow(pair, g1, gg2), pair.flow, **kw)
            rows += [(f"{tag} | zero flow", zero), (f"{tag} | ICP ego", icp)]
            if ego is not None:
                challenge_rows += [(f"{tag} | zero flow", zero), (f"{tag} | ICP ego", icp)]
        if peer is not None:
            pm = scene_flow_metrics(peer, pair.flow, **kw)
            rows.append((f"{tag} | ICP-Flow est_flow", pm))
            challenge_rows.append((f"{tag} | ICP-Flow est_flow", pm))
        row = (f"{tag} | sfl [{label}] {dt:.1f}s kept {fit.n_kept}", m)
        rows.append(row)
        if ego is not None:
            challenge_rows.append(row)

    points = "" if args.points == "preset" else f", {args.points} points per scan"
    ego_words = "" if args.ego == "estimate" else f", ego {args.ego} (each pair's own ego_T)"
    if args.next_scan:
        ego_words += ", synthetic scenes with their next scan"
    print("protocol: whole source scan in; scored on |x|<35, |y|<35, non-ground (reference ground), "
          f"real second scan as target; EPE in metres{points}{ego_words}")
    if rows:
        print(format_metrics_table(rows))
    if challenge_rows:
        print("\nArgoverse 2 challenge metric (ego-compensated; class columns: dynamic normalised EPE)")
        print(challenge_table(challenge_rows))
    for kind, results in synth.items():
        seeds = f"seeds {args.seed_offset}-{args.seed_offset + len(results) - 1}"
        mean = {k: float(np.nanmean([r[0][k] for r in results])) for k in results[0][0]}
        print()
        print(format_metrics_table([(f"synthetic {kind}, mean of {len(results)} {seeds} [{configs['kitti'][0]}]", mean)]))
        print(challenge_table([(f"synthetic {kind}, {seeds} pooled", pooled([r[1] for r in results]))]))
        f, tot = found_total[kind]
        print(f"moving vehicles found: {f} / {tot} ({100 * f / max(tot, 1):.0f} %)")
    if false_rows:
        print("\nfalse movers (scored rows that stand, moved > 0.05 m beyond the ego motion; synthetic summed over seeds): "
              + ", ".join(f"{k} {v}" for k, v in false_rows.items()))
    if times:
        print(f"\nsfl time per pair: median {np.median(times):.2f} s, max {np.max(times):.2f} s, first "
              f"{times[0]:.2f} s (torch threads 1, in process, imports excluded)")


if __name__ == "__main__":
    main()
