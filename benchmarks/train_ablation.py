"""The paper's ablation (table 4) on a CPU: one network, one budget, one seed per row, trained on
labels sfl itself produced, scored on held-out synthetic scenes and on the real pairs with ground truth.

    .venv/bin/python benchmarks/train_ablation.py [--cache ~/.cache/sfl/train_ablation] [--seeds 0,1]
        [--train-seeds 10] [--eval-seeds 3] [--epochs 8] [--samples-per-epoch 48] [--eval-rows 16384]
        [--rows self,none,traditional,paper,gt] [--threads 2]

Training data: synthetic ``benchmark`` and ``urban`` scenes, seeds 1000 .. 1000 + train-seeds - 1
of each, labelled by ``sfl_core.pipeline.estimate`` (preset ``kitti``: the simulator is an HDL-64
in its own sensor frame). The labeller's fits are cached under ``--cache`` (keyed by scene,
seed and labeller config), so a rerun skips labelling; so are finished training runs (reused
when their training and network configs are the same; delete ``CACHE/runs`` after changing the
network's code). Rows, each the same ``SceneFlowNet`` (``default``, 62 k
parameters) with the same budget (``ablation`` preset: ``--epochs`` x ``--samples-per-epoch``
items of 2048 points, batch 4, Adam with a cosine schedule) and seed:

    1 self-supervised   the real pairs (pc1, real pc2), Chamfer + smoothness, no labels
    2 sfl, no aug       the labeller's fits, the fit's own flow (augment preset ``none``)
    3 sfl, trad. aug    the labeller's fits, ``traditional`` (a global rotation + point jitter)
    4 sfl, paper aug    the labeller's fits, ``paper`` global-local augmentation (fresh per item)
    5 exact GT          the simulator's exact motions (the generator's ground truth as a fit), ``none``

Rows 2-5 train as the paper does, on the source and its synthesised target (the source moved by
the label), pc2's rows drawn independently of pc1's. Beside them: zero flow, and the labeller's
own output on each evaluation pair. Evaluation: ``benchmark`` and ``urban`` seeds 2000 ..
2000 + eval-seeds - 1, and the Argoverse 2 pairs with ground truth in ../shared/data (av2-api
7fab2350 and the ICP-Flow demo; labeller preset ``argoverse2``), each scored on the benchmark
protocol (``app.labelling.fit_metrics``: |x|, |y| < 35 m, the pair's own ground removed, the real
second scan as target) on a fixed random subset of ``--eval-rows`` scored rows per pair (the same
rows for every row of the table; 0 = all). Each trained network is scored from its last
checkpoint (no model selection on the evaluation pairs). mDyn is the Argoverse 2 challenge metric
pooled point by point over the set's pairs; the other figures are means over the set's pairs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
ROWS = {
    "self": "1 self-supervised",
    "none": "2 sfl labels, no aug",
    "traditional": "3 sfl labels, trad. aug",
    "paper": "4 sfl labels, paper aug",
    "gt": "5 exact GT labels",
}
COLUMNS = (("EPE3D", "epe3d"), ("AccS", "acc3d_strict"), ("AccR", "acc3d_relax"), ("Outl", "outliers"),
           ("EPEdyn", "epe_dynamic"), ("mDyn", "mdyn"))


def fit_key(preset: str, seed: int, labeller: str) -> str:
    from sfl_core.labeller.config import resolve_labeller_config

    digest = hashlib.sha256(json.dumps(resolve_labeller_config(labeller).to_dict(), sort_keys=True,
                                       default=str).encode()).hexdigest()[:10]
    return f"{preset}_s{seed}_{labeller}_{digest}"


def cached_fit(cache: Path, key: str, pair, labeller: str, log) -> tuple[object, float]:
    """The labeller's fit of ``pair`` from the cache, or made now and cached; (fit, seconds spent)."""
    from sfl_core.labeller.fit import load_fit, save_fit
    from sfl_core.pipeline import estimate

    path = cache / "fits" / f"{key}.npz"
    if path.is_file():
        return load_fit(path), 0.0
    t0 = time.perf_counter()
    fit = estimate(pair, labeller)
    seconds = time.perf_counter() - t0
    path.parent.mkdir(parents=True, exist_ok=True)
    save_fit(path, fit)
    log(f"  labelled {key} in {seconds:.1f} s")
    return fit, seconds


def truth_fit(sim):
    """The simulator's exact motions as a MotionFit: every moving object a kept box with its true
    transform, every other row the true ego motion; its flow is the ground truth."""
    from sfl_core.labeller.fit import MotionFit

    pair, K = sim.pair, len(sim.boxes1)
    inst = pair.instances
    moving_row = (inst >= 0) & sim.moving[np.maximum(inst, 0)]
    point_box = np.where(moving_row, inst, -1).astype(np.int64)
    return MotionFit(ego_T=sim.ego_T.copy(), boxes=sim.boxes1.copy(), box_T=sim.box_T.copy(),
                     motion_prob=sim.moving.astype(np.float64), kept=sim.moving.copy(),
                     box_points=np.bincount(inst[inst >= 0], minlength=K), point_box=point_box,
                     flow=pair.flow.copy(), ground1=pair.ground1.copy())


def eval_rows(pair, n: int, seed: int) -> np.ndarray | None:
    """A fixed random subset of ``n`` rows of the pair's scoring mask (None: all, when n is 0 or more)."""
    from sfl_core.metrics import evaluation_mask

    pool = np.flatnonzero(evaluation_mask(pair.pc1, ground=pair.ground1))
    if n <= 0 or len(pool) <= n:
        return None
    rows = np.zeros(len(pair.pc1), dtype=bool)
    rows[np.random.default_rng(seed).choice(pool, size=n, replace=False)] = True
    return rows


def score(cases, flows) -> dict:
    """Pooled metrics of ``flows[name]`` over ``cases`` [(name, pair, rows)]."""
    from app.labelling import fit_metrics
    from sfl_core.flownet.validate import pool_metrics

    per = []
    for name, pair, rows in cases:
        flow = flows[name]
        if rows is not None:
            flow = np.where(rows[:, None], flow, np.nan).astype(np.float32)  # unscored rows drop out
        per.append(fit_metrics(pair, _Flow(flow)))
    return pool_metrics(per)


class _Flow:
    def __init__(self, flow):
        self.flow = flow


def fmt(v, spec=".4f"):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def main() -> None:
    import torch

    from sfl_core.augment.dataset import AugmentedFlowDataset
    from sfl_core.flownet import TRAIN_PRESETS, LabelSamples, PairSamples, ValidationSet, label_source, train
    from sfl_core.flownet.infer import predict_flow
    from sfl_core.flownet.model import resolve_flownet_config
    from sfl_core.flownet.run import read_run_config
    from sfl_core.flownet.train import load_model, set_threads
    from sfl_core.io import load_pair
    from sfl_core.preprocess.ground import ground_mask
    from sfl_core.synthetic import simulate_pair

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "sfl" / "train_ablation",
                    help="where the labeller's fits and the trained runs are kept (reused by a rerun)")
    ap.add_argument("--seeds", default="0,1", help="training seeds (each row once per seed)")
    ap.add_argument("--train-seeds", type=int, default=10, help="scenes per preset (benchmark, urban) to train on")
    ap.add_argument("--eval-seeds", type=int, default=3, help="held-out scenes per preset to score on")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--samples-per-epoch", type=int, default=48)
    ap.add_argument("--eval-rows", type=int, default=16384, help="scored rows per evaluation pair (0 = all)")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    t_all = time.perf_counter()
    set_threads(args.threads)
    torch.set_num_threads(args.threads)
    cache = args.cache
    cache.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {', '.join(ROWS)}")

    def log(msg):
        print(f"[{time.perf_counter() - t_all:7.1f} s] {msg}", flush=True)

    # Training scenes and the labeller's fits of them.
    t0 = time.perf_counter()
    train_sims = [(p, s, simulate_pair(p, seed=s)) for p in ("benchmark", "urban")
                  for s in range(1000, 1000 + args.train_seeds)]
    fits, label_seconds = [], 0.0
    for preset, s, sim in train_sims:
        fit, sec = cached_fit(cache, fit_key(preset, s, "kitti"), sim.pair, "kitti", log)
        fits.append(fit)
        label_seconds += sec
    label_quality = score([(f"{p} s{s}", sim.pair, None) for p, s, sim in train_sims],
                          {f"{p} s{s}": f.flow for (p, s, sim), f in zip(train_sims, fits)})
    log(f"training set: {len(train_sims)} scenes, labelled in {label_seconds:.0f} s this run "
        f"(cache: {cache}); the labels against the generator's truth: EPE3D {fmt(label_quality['epe3d'])}, "
        f"dynamic EPE {fmt(label_quality['epe_dynamic'])}, AccR {fmt(label_quality['acc3d_relax'])}")

    # Evaluation pairs: held-out synthetic scenes and the real Argoverse 2 pairs with ground truth.
    sets: dict[str, list] = {"synthetic": [], "real AV2": []}
    for p in ("benchmark", "urban"):
        for s in range(2000, 2000 + args.eval_seeds):
            pair = simulate_pair(p, seed=s).pair
            sets["synthetic"].append((f"{p} s{s}", pair, "kitti"))
    for name, path in (("av2-api 7fab2350", DATA / "av2-api" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"),
                       ("icp-flow demo", DATA / "icp-flow" / "demo.npz")):
        if path.exists():
            sets["real AV2"].append((name, load_pair(path), "argoverse2"))
    sets = {k: v for k, v in sets.items() if v}
    cases = {k: [(n, p, eval_rows(p, args.eval_rows, 7 + i)) for i, (n, p, _) in enumerate(v)] for k, v in sets.items()}
    grounds = {n: (ground_mask(p.pc1), ground_mask(p.pc2)) for v in sets.values() for n, p, _ in v}
    baselines = {"zero flow": {n: np.zeros_like(p.pc1) for v in sets.values() for n, p, _ in v}}
    labeller, label_eval_s = {}, 0.0
    for v in sets.values():
        for n, p, preset in v:
            fit, sec = cached_fit(cache, fit_key(n.replace(" ", "_"), 0, preset), p, preset, log)
            labeller[n] = fit.flow
            label_eval_s += sec
    baselines["labeller (per pair)"] = labeller

    # The rows.
    budget = replace(TRAIN_PRESETS["ablation"], epochs=args.epochs, samples_per_epoch=args.samples_per_epoch,
                     threads=args.threads)
    val = [ValidationSet("val", tuple(simulate_pair("benchmark", seed=s).pair for s in (3000, 3001)))]

    def sources(row: str, seed: int):
        if row == "self":
            return [PairSamples([sim.pair for _, _, sim in train_sims], supervised=False, name="training pairs")]
        if row == "gt":
            srcs = [label_source(truth_fit(sim), sim.pair, name=f"{p} s{s}") for p, s, sim in train_sims]
            aug = "none"
        else:
            srcs = [label_source(f, sim.pair, name=f"{p} s{s}") for (p, s, sim), f in zip(train_sims, fits)]
            aug = row
        return [LabelSamples(AugmentedFlowDataset(srcs, aug, n_points=8192, seed=seed, repeats=1), name=f"{row} labels")]

    results: dict[tuple[str, int], dict] = {}
    for seed in seeds:
        for row in rows:
            cfg = replace(budget, seed=seed, self_supervised=row == "self", augment=None if row == "self" else
                          ("none" if row == "gt" else row))
            run = cache / "runs" / f"{row}_seed{seed}"
            done = run / "run.json"
            if done.is_file() and json.loads(done.read_text()).get("status") == "done" and \
                    read_run_config(run)["train"] == cfg.to_dict() and \
                    read_run_config(run)["model"] == resolve_flownet_config(cfg.model).to_dict():
                train_s = read_run_config(run).get("train_seconds")
                log(f"{ROWS[row]} seed {seed}: reusing the finished run {run}")
            else:
                if run.exists():
                    import shutil

                    shutil.rmtree(run)
                t0 = time.perf_counter()
                result = train(sources(row, seed), cfg, run, validation=val,
                               describe={"ablation_row": row, "command": "benchmarks/train_ablation.py"})
                train_s = time.perf_counter() - t0
                info = read_run_config(run)
                info["train_seconds"] = train_s
                (run / "config.json").write_text(json.dumps(info, indent=2) + "\n")
                last = result.rows[-1]
                log(f"{ROWS[row]} seed {seed}: trained in {train_s:.0f} s "
                    f"({last['samples_per_s']:.2f} samples/s in the last epoch), val EPE3D "
                    f"{fmt(((last['val'] or {}).get('all') or {}).get('epe3d'))}")
            model, tcfg = load_model(run, "last")
            t0 = time.perf_counter()
            flows = {}
            for k, v in sets.items():
                for i, (n, p, _) in enumerate(v):
                    r = dict((c[0], c[2]) for c in cases[k])[n]
                    g1, g2 = grounds[n]
                    flows[n] = predict_flow(model, p.pc1, p.pc2, n_points=tcfg.points, ground1=g1, ground2=g2,
                                            rows=r, seed=seed + i, name=n).flow
            results[(row, seed)] = {"train_s": train_s, "eval_s": time.perf_counter() - t0,
                                    **{k: score(cases[k], flows) for k in sets}}

    # The table.
    names = list(sets)
    head = f"{'row':<27}{'seed':>5}{'train s':>9}"
    for k in names:
        head += " | " + k[:14].ljust(14) + "".join(t.rjust(8) for t, _ in COLUMNS)
    print()
    print(f"Per-row budget: {budget.epochs} epochs x {budget.samples_per_epoch} items of {budget.points} points "
          f"(batch {budget.batch_size}, {budget.epochs * math.ceil(budget.samples_per_epoch / budget.batch_size)} "
          f"Adam steps, lr {budget.lr:g} cosine to {budget.lr * budget.lr_final_ratio:g}); network "
          f"{budget.model}; {len(train_sims)} training scenes; evaluation rows per pair: "
          f"{args.eval_rows or 'all'}; scored from last.pt")
    print(head)
    print("-" * len(head))

    def line(label, seed, train_s, res):
        out = f"{label:<27}{seed:>5}{fmt(train_s, '.0f'):>9}"
        for k in names:
            out += " | " + " " * 14 + "".join(fmt(res[k].get(key)).rjust(8) for _, key in COLUMNS)
        return out

    for name, flows in baselines.items():
        print(line(name, "-", None, {k: score(cases[k], flows) for k in names}))
    for row in rows:
        for seed in seeds:
            print(line(ROWS[row], seed, results[(row, seed)]["train_s"], results[(row, seed)]))
    if len(seeds) > 1:
        print()
        print(f"mean over seeds {args.seeds} (+- half the range):")
        for row in rows:
            out = f"{ROWS[row]:<27}"
            for k in names:
                cells = []
                for title, key in COLUMNS:
                    vals = [v for v in (results[(row, s)][k].get(key) for s in seeds) if v is not None]
                    cells.append(f"{title} {np.mean(vals):.4f}+-{(max(vals) - min(vals)) / 2:.4f}" if vals else f"{title} -")
                out += " | " + k + ": " + ", ".join(cells)
            print(out)
    print()
    print(f"labels used for rows 2-4 (labeller on the training scenes vs the generator's truth): EPE3D "
          f"{fmt(label_quality['epe3d'])}, AccS {fmt(label_quality['acc3d_strict'])}, dynamic EPE "
          f"{fmt(label_quality['epe_dynamic'])}, mDyn {fmt(label_quality.get('mdyn'))}")
    print(f"total wall time {time.perf_counter() - t_all:.0f} s (labelling this run: "
          f"{label_seconds + label_eval_s:.0f} s; torch threads {args.threads})")


if __name__ == "__main__":
    main()
