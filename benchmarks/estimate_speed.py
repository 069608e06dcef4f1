"""Speed and memory of ``sfl estimate`` on the real pairs, against Open3D point-to-plane ICP.

    .venv/bin/python benchmarks/estimate_speed.py [--repeats 2] [--only av2,icp,kitti94,kitti198]
        [--settings sample,all,icp,first,cli]

For every pair, each setting runs in a fresh process (torch threads = 1, as batch labelling runs
one process per core), timed in-process: preprocessing (ground fit, normals of both scans, trees)
plus optimisation plus the flow for every row of the source, excluding interpreter start-up and
file reading. Settings:

- ``sample``: the preset as shipped, fitting on 8192 sampled points, then a rigid flow for all rows;
- ``all``: fitting on every non-ground point in the crop (``n_points=None``), the slow reference;
- ``icp``: Open3D point-to-plane ICP (ego only, non-ground points in the box, from the identity);
- ``first``: the preset as shipped, no warm-up: the first call of a fresh process (what a single
  ``sfl estimate`` pays, imports excluded) and the second one, and the difference;
- ``cli``: the whole ``sfl estimate --pair PAIR --out OUT.npz`` command as a user runs it, cold
  (interpreter start, imports, reading the pair, the fit, writing the file), wall time.

Printed per pair: seconds (median of ``--repeats``), peak resident memory of the process, EPE3D on
the benchmark protocol (so the accuracy cost of sampling shows), and the sfl / ICP time ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(case: str, setting: str, repeats: int) -> dict:
    """Run one (pair, setting) in this process and return its figures."""
    import dataclasses
    import resource
    import time

    import numpy as np
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from real_pairs import icp_ego_flow, load_cases

    from sfl_core.labeller.config import LABELLER_PRESETS
    from sfl_core.metrics import evaluation_mask, scene_flow_metrics
    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    name, pair, g1, g2, preset, _, _ = load_cases({case}, 0)[0]
    cfg = LABELLER_PRESETS[preset]
    if setting == "all":
        cfg = dataclasses.replace(cfg, preprocess=dataclasses.replace(cfg.preprocess, n_points=None))
    # Warm up on a tiny scene so that lazy imports (open3d, torch kernels) are not timed.
    from sfl_core.synthetic import simulate_pair

    if setting == "first":
        first = []
        for _ in range(2):
            t = time.perf_counter()
            fit = estimate(pair, cfg)
            first.append(time.perf_counter() - t)
        return {"name": name, "setting": setting, "seconds": first[0], "second": first[1], "rows": int(len(pair.pc1)),
                "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "epe3d": float("nan"),
                "epe_dynamic": float("nan"), "kept": fit.n_kept, "iterations": fit.info["iterations"]}
    estimate(simulate_pair("tiny", seed=0).pair, "fast")
    times, flow, info = [], None, {}
    for _ in range(repeats):
        t = time.perf_counter()
        if setting == "icp":
            flow = icp_ego_flow(pair, g1, g2 if g2 is not None else np.zeros(len(pair.pc2), bool))
        else:
            fit = estimate(pair, cfg)
            flow = fit.flow
            info = {"kept": fit.n_kept, "iterations": fit.info["iterations"],
                    "steps": {k: round(v, 3) for k, v in fit.timings.items()}}
        times.append(time.perf_counter() - t)
    mask = evaluation_mask(pair.pc1, ground=g1) & pair.valid1
    m = scene_flow_metrics(flow, pair.flow, mask=mask, dynamic=pair.dynamic)
    return {
        "name": name, "setting": setting, "seconds": float(np.median(times)), "rows": int(len(pair.pc1)),
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "epe3d": m["epe3d"], "epe_dynamic": m.get("epe_dynamic", float("nan")), **info,
    }


PAIR_FILES = {
    "av2": ("av2-api/7fab2350-7eaf-3b7e-a39d-6937a4c1bede", "argoverse2"),
    "icp": ("icp-flow/demo.npz", "argoverse2"),
    "kitti94": ("kitti-odometry-00/derived/pair_000094_000095_egoflow.npz", "kitti"),
    "kitti198": ("kitti-odometry-00/derived/pair_000198_000199_egoflow.npz", "kitti"),
}


def cli_run(case: str) -> dict | None:
    """Wall time of the whole ``sfl estimate --pair`` command on one pair (a fresh process)."""
    import tempfile
    import time

    rel, preset = PAIR_FILES[case]
    path = ROOT.parent / "shared" / "data" / rel
    if not path.exists():
        return None
    sfl = Path(sys.executable).with_name("sfl")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = subprocess.run([str(sfl), "estimate", "--pair", str(path), "--out", f"{tmp}/fit.npz", "--preset", preset],
                             capture_output=True, text=True)
        wall = time.perf_counter() - t
    if out.returncode != 0:
        print(f"{case} cli: failed\n{out.stdout[-1000:]}{out.stderr[-1000:]}", file=sys.stderr)
        return None
    return {"name": case, "setting": "cli", "seconds": wall, "rows": 0, "peak_mb": float("nan"),
            "epe3d": float("nan"), "epe_dynamic": float("nan"), "line": out.stdout.strip().splitlines()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--only", default="av2,icp,kitti94,kitti198")
    ap.add_argument("--settings", default="sample,all,icp")
    ap.add_argument("--child", nargs=2, metavar=("CASE", "SETTING"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child[0], args.child[1], args.repeats)))
        return
    rows = []
    for case in args.only.split(","):
        for setting in args.settings.split(","):
            if setting == "cli":
                r = cli_run(case)
                if r is not None:
                    rows.append(r)
                continue
            out = subprocess.run(
                [sys.executable, __file__, "--repeats", str(args.repeats), "--child", case, setting],
                capture_output=True, text=True, cwd=ROOT,
            )
            if out.returncode != 0:
                print(f"{case} {setting}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
                continue
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("torch threads 1; seconds = preprocessing + optimisation + flow for every row (median of "
          f"{args.repeats}); EPE on the benchmark protocol")
    print(f"{'pair':<28}{'setting':<8}{'rows':>8}{'seconds':>9}{'peak MB':>9}{'EPE3D':>9}{'EPEdyn':>9}  kept / iterations")
    by = {}
    for r in rows:
        by[(r["name"], r["setting"])] = r
        extra = f"{r.get('kept', '-')} / {r.get('iterations', '-')}"
        if r["setting"] == "first":
            extra += f"; second call {r['second']:.2f} s, first-call excess {r['seconds'] - r['second']:+.2f} s"
        if r["setting"] == "cli":
            extra = "whole command, cold: " + r["line"][:80]
        print(f"{r['name'][:27]:<28}{r['setting']:<8}{r['rows']:>8}{r['seconds']:>9.2f}{r['peak_mb']:>9.0f}"
              f"{r['epe3d']:>9.4f}{r['epe_dynamic']:>9.3f}  {extra}")
    firsts = [r["seconds"] - r["second"] for r in rows if r["setting"] == "first"]
    if firsts:
        import statistics

        print(f"median first-call excess (fresh process, no warm-up, imports excluded): {statistics.median(firsts):+.2f} s")
    sample = [r["seconds"] for r in rows if r["setting"] == "sample"]
    if sample:
        import statistics

        print(f"median sfl seconds per pair (8192-point fit, flow for every row): {statistics.median(sample):.2f}")
        ratios = [by[(n, "sample")]["seconds"] / by[(n, "icp")]["seconds"]
                  for (n, s) in by if s == "sample" and (n, "icp") in by]
        if ratios:
            print(f"median time ratio sfl / Open3D ICP: {statistics.median(ratios):.1f}")
        print(f"peak memory: {max(r['peak_mb'] for r in rows if r['peak_mb'] == r['peak_mb']):.0f} MB")


if __name__ == "__main__":
    main()
