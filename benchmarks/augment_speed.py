"""Label generation speed and the label-quality report on the real pairs in ../shared/data.

Run: ``.venv/bin/python benchmarks/augment_speed.py [--data PATH] [--repeat 50] [--batch 100]``.

Prints (one torch thread, as in a data-loader worker):

1. time to draw one augmentation and generate its label (``paper`` preset) for 8192 sampled rows
   and for every row of a full-resolution pair (median and fastest of ``--repeat`` draws);
2. labels per second for a batch of ``--batch`` variants of one pair, at both sizes, and samples
   per second of the training dataset (8192 points);
3. the label-quality report (:func:`sfl_core.quality.label_quality`: mean capped NN distance of the
   fit-warped non-ground source rows to the real target, share of rows beyond 0.3 m, number of
   kept boxes) of ``sfl_core.pipeline.estimate(pair, preset)`` on each real pair: preset
   ``argoverse2`` for the Argoverse 2 pairs, ``kitti`` for KITTI. The zero-flow figure is printed
   beside it for scale. Ground: the pipeline's own fitted ground of scan 1.

Timings use the first pair's fit (a synthetic ``default`` scene when no real data is present).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from sfl_core.augment import augment, generate_labels
from sfl_core.augment.dataset import AugmentedFlowDataset
from sfl_core.labeller.fit import MotionFit
from sfl_core.quality import label_quality
from sfl_core.types import ScanPair

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PAIRS = (
    ("av2-api 7fab2350", "av2-api/derived/7fab2350_315966265259836000_pair.npz", "argoverse2"),
    ("icp-flow demo", "icp-flow/demo.npz", "argoverse2"),
    ("kitti-odom-00 94-95", "kitti-odometry-00/derived/pair_000094_000095_egoflow.npz", "kitti"),
    ("kitti-odom-00 198-199", "kitti-odometry-00/derived/pair_000198_000199_egoflow.npz", "kitti"),
)


def time_labels(points: np.ndarray, fit: MotionFit, rows: np.ndarray | None, repeat: int) -> tuple[float, float]:
    """Median and fastest seconds for augment + generate_labels over ``repeat`` variants."""
    times = []
    for v in range(repeat):
        t = time.perf_counter()
        generate_labels(points, fit, augment(fit, "paper", 0, variant=v), rows=rows)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(np.min(times))


def batch_rate(points: np.ndarray, fit: MotionFit, rows: np.ndarray | None, batch: int) -> float:
    """Labels per second for ``batch`` variants generated one after another."""
    t = time.perf_counter()
    for v in range(batch):
        generate_labels(points, fit, augment(fit, "paper", 1, variant=v), rows=rows)
    return batch / (time.perf_counter() - t)


def synthetic_fit() -> tuple[str, np.ndarray, MotionFit]:
    """An exact fit of a synthetic default scene (used when no real pair is present)."""
    from sfl_core.synthetic import simulate_pair

    sp = simulate_pair("default", seed=0)
    inst = sp.pair.instances
    K = len(sp.boxes1)
    point_box = np.where((inst >= 0) & sp.moving[np.maximum(inst, 0)], inst, -1).astype(np.int64)
    fit = MotionFit(ego_T=sp.ego_T, boxes=sp.boxes1, box_T=sp.box_T, motion_prob=sp.moving.astype(float),
                    kept=sp.moving.copy(), box_points=np.bincount(inst[inst >= 0], minlength=K),
                    point_box=point_box, flow=sp.pair.flow)
    return "synthetic default seed 0", sp.pair.pc1, fit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--batch", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from sfl_core.io import load_pair
    from sfl_core.pipeline import estimate
    from sfl_core.preprocess import preprocess
    from sfl_core.labeller.config import resolve_labeller_config

    fits: list[tuple[str, str, ScanPair, MotionFit, np.ndarray, float]] = []
    for name, rel, preset in PAIRS:
        path = args.data / rel
        if not path.is_file():
            print(f"{name}: {path} absent, skipped")
            continue
        pair = load_pair(path)
        prepared = preprocess(pair, resolve_labeller_config(preset).preprocess)
        t = time.perf_counter()
        try:
            fit = estimate(pair, preset, prepared=prepared)
        except Exception as exc:  # report and go on: the benchmark covers the pairs that fit
            print(f"{name}: estimate({preset!r}) failed: {type(exc).__name__}: {exc}")
            continue
        fits.append((name, preset, pair, fit, prepared.ground1, time.perf_counter() - t))

    if fits:
        label_name, points, fit = fits[0][0], fits[0][2].pc1, fits[0][3]
    else:
        label_name, points, fit = synthetic_fit()
    finite = np.flatnonzero(np.isfinite(points).all(axis=1))
    rows = np.random.default_rng(0).choice(finite, size=min(8192, len(finite)), replace=False)
    generate_labels(points, fit, augment(fit, "paper", 0), rows=rows)  # warm-up

    print(f"\nLabel speed ('paper' preset, 1 torch thread) on {label_name}: {len(points)} rows, "
          f"{fit.n_kept} kept boxes, {int(fit.dynamic.sum())} dynamic rows")
    print(f"{'rows':>8} {'ms / label (median)':>20} {'(fastest)':>10} {'labels / s (batch of %d)' % args.batch:>26}")
    for n_rows, r in ((len(rows), rows), (len(points), None)):
        med, best = time_labels(points, fit, r, args.repeat)
        rate = batch_rate(points, fit, r, args.batch)
        print(f"{n_rows:>8} {1e3 * med:>20.2f} {1e3 * best:>10.2f} {rate:>26.1f}")
    ds = AugmentedFlowDataset([(fit, points)], "paper", n_points=8192, shuffle_pc2=True, repeats=args.batch)
    t = time.perf_counter()
    for i in range(len(ds)):
        ds[i]
    print(f"training dataset: {len(ds) / (time.perf_counter() - t):.1f} samples / s "
          "(8192 points, fresh augmentation, pc2 shuffled, torch tensors)")

    print("\nLabel quality of estimate(pair, preset) against the real target "
          "(non-ground rows, NN distance capped at 1 m, outliers > 0.3 m)")
    head = (f"{'pair':<22} {'preset':<11} {'rows':>7} {'quality m':>10} {'outliers':>9} "
            f"{'zero-flow q':>12} {'kept boxes':>11} {'box q (mean)':>13} {'fit s':>7}")
    print(head)
    for name, preset, pair, fit, ground, seconds in fits:
        rep = label_quality(pair.pc1, fit, pair.pc2, ground=ground)
        zero = MotionFit(ego_T=np.eye(4), boxes=np.zeros((0, 7)), box_T=np.zeros((0, 4, 4)),
                         motion_prob=np.zeros(0), kept=np.zeros(0, bool), box_points=np.zeros(0, np.int64),
                         point_box=np.full(len(pair.pc1), -1), flow=np.zeros_like(pair.pc1))
        base = label_quality(pair.pc1, zero, pair.pc2, ground=ground)
        box_q = rep.box_quality[np.isfinite(rep.box_quality)]
        box_txt = f"{box_q.mean():.3f}" if len(box_q) else "-"
        print(f"{name:<22} {preset:<11} {rep.n_points:>7} {rep.quality:>10.4f} {rep.outlier_share:>9.4f} "
              f"{base.quality:>12.4f} {rep.n_kept:>11} {box_txt:>13} {seconds:>7.1f}")


if __name__ == "__main__":
    main()
