"""Poses as evidence: the labeller's three ego modes on every pair with a pose ego motion.

    .venv/bin/python benchmarks/ego_modes.py [--only av2,icp,kitti94,kitti198,synthetic] [--synthetic-seeds 3]

Each pair is labelled three times, with ``ego_mode`` ``estimate`` (the scans alone), ``poses``
(the pose ego motion held fixed) and ``poses-init`` (the pose ego motion refined), with the
default preset of its format (``argoverse2`` for the Argoverse 2 log and the ICP-Flow demo,
``kitti`` for KITTI and the synthetic LiDAR). Pairs, from ../shared/data where present:

- av2-api 7fab2350 (``av2-log``): ground-truth flow with classes; pose ego motion from
  ``ego_motion.npz``;
- icp-flow demo: ground-truth flow; pc1 is already ego-compensated, so its pose ego motion is
  the identity;
- kitti-odometry-00 94-95 and 198-199: ego-only flow from the sequence poses (scored as "ego
  EPE": moving objects count as errors for every mode); pose ego motion ``T_velo1_to_velo2``;
- synthetic ``benchmark`` scenes (seeds ``0 .. --synthetic-seeds - 1``) with their true ego
  motion, and the first of them with that pose perturbed by 0.3 m and 2 degrees (a bad pose,
  which ``poses`` keeps and ``poses-init`` should correct and flag). Several seeds, because
  whether the labeller finds a fast car right beside the sensor can flip with a change of the
  initial ego motion far below a millimetre (measured on seed 0): one scene's EPE says little
  about a mode.

Columns: EPE3D (or ego EPE) on |x|, |y| < 35 m, non-ground (the pair's reference ground, as
``benchmarks/real_pairs.py``), the Argoverse 2 challenge's mean dynamic normalised EPE (mDyn)
where the pair has classes, the disagreement between the pose ego motion and the fit's final one
(metres, degrees), whether that flags the pair for review (``app.labelling``'s thresholds), the
final ego motion's error against the pair's own ego motion (``true err``: the same figures except
on the perturbed row, where the pair's ego motion is the truth and the pose is not) and the
seconds of the fit (torch threads 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MODES = ("estimate", "poses", "poses-init")


def load_cases(only: set[str], n_synthetic: int):
    """(name, pair, reference ground1, preset, pose ego motion, score label) per available pair."""
    from sfl_core.io import load_pair
    from sfl_core.ops.so3 import make_transform, se3_compose, so3_exp
    from sfl_core.synthetic import simulate_pair

    cases = []
    log = DATA / "av2-api" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    if "av2" in only and log.is_dir():
        p = load_pair(log, format="av2-log")
        cases.append(("av2-api 7fab2350", p, p.ground1, "argoverse2", p.ego_T, "EPE3D"))
    demo = DATA / "icp-flow" / "demo.npz"
    if "icp" in only and demo.is_file():
        p = load_pair(demo)
        cases.append(("icp-flow demo", p, p.ground1, "argoverse2", p.ego_T, "EPE3D"))
    for key, stem in (("kitti94", "pair_000094_000095"), ("kitti198", "pair_000198_000199")):
        f = DATA / "kitti-odometry-00" / "derived" / f"{stem}_egoflow.npz"
        if key in only and f.is_file():
            p = load_pair(f)
            cases.append((f"kitti-00 {stem[5:]}", p, p.pc1[:, 2] <= -1.4, "kitti", p.ego_T, "ego EPE"))
    for seed in range(n_synthetic if "synthetic" in only else 0):
        p = simulate_pair("benchmark", seed=seed).pair
        cases.append((f"synthetic benchmark s{seed}", p, p.ground1, "kitti", p.ego_T, "EPE3D"))
        if seed == 0:
            off = make_transform(so3_exp(np.radians([0.0, 0.0, 2.0])), np.array([0.3, 0.0, 0.0]))
            cases.append((f"synthetic s{seed}, pose off 0.3 m 2 deg", p, p.ground1, "kitti",
                          se3_compose(off, p.ego_T), "EPE3D"))
    return [c for c in cases if c[4] is not None]


def main() -> None:
    import torch

    from app.labelling import ego_flag
    from sfl_core.labeller.config import resolve_labeller_config
    from sfl_core.labeller.ego import ego_disagreement
    from sfl_core.metrics import evaluation_mask, scene_flow_metrics
    from sfl_core.pipeline import estimate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="av2,icp,kitti94,kitti198,synthetic")
    ap.add_argument("--synthetic-seeds", type=int, default=3, help="synthetic benchmark scenes, seeds 0 .. N-1")
    args = ap.parse_args()
    torch.set_num_threads(1)

    def cell(x, spec=".4f"):
        return "-" if x is None or not np.isfinite(x) else format(x, spec)

    header = (f"{'pair':<36} {'mode':<11} {'score':<8} {'EPE':>8} {'mDyn':>7} {'ego dt m':>9} {'ego deg':>8} "
              f"{'flag':>5} {'true err m/deg':>15} {'kept':>5} {'s':>6}")
    lines = [header, "-" * len(header)]
    t_all = time.perf_counter()
    for name, pair, ground1, preset, pose, label in load_cases(set(args.only.split(",")), args.synthetic_seeds):
        mask = evaluation_mask(pair.pc1, ground=ground1) & pair.valid1
        ego_flow = pair.ego_flow if pair.classes is not None else None
        cfg = resolve_labeller_config(preset)
        for mode in MODES:
            t = time.perf_counter()
            fit = estimate(pair, dataclasses.replace(cfg, ego_mode=mode), pose_ego=pose)
            dt = time.perf_counter() - t
            m = scene_flow_metrics(fit.flow, pair.flow, mask=mask, dynamic=pair.dynamic, classes=pair.classes,
                                   ego_flow=ego_flow)
            ego = fit.info["ego"]
            flagged = ego_flag(ego["dt_m"], ego["drot_deg"], "poses") is not None
            err_m, err_deg = ego_disagreement(pair.ego_T, fit.ego_T)
            lines.append(f"{name:<36} {mode:<11} {label:<8} {cell(m['epe3d']):>8} {cell(m.get('mdyn'), '.3f'):>7} "
                         f"{cell(ego['dt_m']):>9} {cell(ego['drot_deg'], '.3f'):>8} {'yes' if flagged else 'no':>5} "
                         f"{err_m:>8.4f}/{err_deg:<6.3f} {fit.n_kept:>5} {dt:>6.1f}")
            print(lines[-1], flush=True)
    print()
    print("protocol: whole source scan in; scored on |x|<35, |y|<35, non-ground (reference ground), real second "
          "scan as target; EPE in metres; 'ego EPE' = against ego-only flow (moving objects count as errors); "
          "ego dt / deg = the fit's final ego motion against the pose ego motion (for the perturbed row: against "
          "the perturbed pose); torch threads 1")
    print("\n".join(lines))
    print(f"\ntotal {time.perf_counter() - t_all:.0f} s")


if __name__ == "__main__":
    main()
