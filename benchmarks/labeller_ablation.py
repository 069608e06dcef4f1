"""Ablations of the labeller's documented choices, on the tuning set (synthetic + AV2 + KITTI 94-95).

    .venv/bin/python benchmarks/labeller_ablation.py [--synthetic-seeds 5]

Variants: the adaptive-alpha rules (fixed, anneal, paper, official), the reverse
target-to-warped term (the paper's delta, read as the second half of a two-sided Chamfer
distance), the Gauss-Newton motion steps against plain Adam, the residual seeds, and the ego
polish with and without ground rows, the iteration budget, how grid anchors give way to seeds,
box completion by motion, and how boxes get their vertical motion. Prints EPE3D / dynamic EPE per case and the synthetic mean.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

VARIANTS = {
    "default": {},
    "alpha anneal": {"optimize": {"alpha_rule": "anneal"}},
    "alpha paper": {"optimize": {"alpha_rule": "paper"}},
    "alpha official": {"optimize": {"alpha_rule": "official"}},
    "reverse term 0.5": {"optimize": {"w_reverse": 0.5}},
    "adam motions": {"optimize": {"motion_solver": "adam"}},
    "no seeds": {"seeds": False},
    "polish without ground": {"polish": {"with_ground": False}},
    "300 iterations": {"optimize": {"iterations": 300}},
    "seed overlap 0.3": {"anchors": {"seed_overlap": 0.3}},
    "completion by shape only": {"keep": {"complete_by_motion": False}},
    "vertical surfaces": {"keep": {"vertical": "surfaces"}},
    "no vertical": {"keep": {"vertical": "none"}},
    "hidden points charged in full": {"optimize": {"hidden_cost": None}},
    "hidden cost 0.2": {"optimize": {"hidden_cost": 0.2}},
    "hidden cost 0.3": {"optimize": {"hidden_cost": 0.3}},
    "observe without margin": {"keep": {"observe_margins": (0.0,)}},
    "observe with margin 0.3 only": {"keep": {"observe_margins": (0.3,)}},
    "observe with the optimiser's slack": {"keep": {"observe_slack": None}},
    "no extension beyond the far end": {"keep": {"complete_length": 0.0}},
}


def apply(cfg, variant: dict):
    for part, kw in variant.items():
        if isinstance(kw, dict):
            cfg = dataclasses.replace(cfg, **{part: dataclasses.replace(getattr(cfg, part), **kw)})
        else:
            cfg = dataclasses.replace(cfg, **{part: kw})
    return cfg


def main() -> None:
    import torch

    from real_pairs import load_cases, vehicles_found
    from sfl_core.labeller.config import LABELLER_PRESETS
    from sfl_core.metrics import evaluation_mask, scene_flow_metrics
    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import SyntheticPair

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synthetic-seeds", type=int, default=5)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args()
    torch.set_num_threads(1)
    cases = load_cases({"av2", "kitti94", "synthetic"}, args.synthetic_seeds)
    print(f"{'variant':<38}{'av2 EPE/dyn':>16}{'kitti94 EPE':>13}{'synth EPE/dyn':>16}{'found':>8}")
    for name in args.variants.split(","):
        real, synth, found = {}, [], [0, 0]
        for cname, obj, g1, _, preset, _, _ in cases:
            sim = obj if isinstance(obj, SyntheticPair) else None
            pair = sim.pair if sim else obj
            fit = estimate(pair, apply(LABELLER_PRESETS[preset], VARIANTS[name]))
            mask = evaluation_mask(pair.pc1, ground=g1) & pair.valid1
            m = scene_flow_metrics(fit.flow, pair.flow, mask=mask, dynamic=pair.dynamic)
            if sim is not None:
                synth.append((m["epe3d"], m["epe_dynamic"]))
                f, t = vehicles_found(sim, fit, mask)
                found[0] += f
                found[1] += t
            else:
                real[cname.split()[0]] = m
        av2 = real.get("av2-api", {})
        k94 = real.get("kitti-00", {})
        se = np.mean(synth, axis=0) if synth else (np.nan, np.nan)
        print(f"{name:<38}{av2.get('epe3d', np.nan):>9.4f}/{av2.get('epe_dynamic', np.nan):.3f}"
              f"{k94.get('epe3d', np.nan):>13.4f}{se[0]:>9.4f}/{se[1]:.3f}{found[0]:>5}/{found[1]}")


if __name__ == "__main__":
    main()
