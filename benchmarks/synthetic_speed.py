"""Seconds per simulated pair and point counts for each synthetic scene preset.

    .venv/bin/python benchmarks/synthetic_speed.py [--seeds 5] [--presets tiny default benchmark]

A pair is two instantaneous scans plus all ground truth (flow, masks, boxes); the per-scan
ray-casting time is timed separately on the first seed's layout.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sfl_core.synthetic import SCENE_PRESETS, simulate_pair
from sfl_core.synthetic.lidar import cast_rays
from sfl_core.synthetic.scene import draw_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="Pairs per preset (seeds 0..N-1).")
    parser.add_argument("--presets", nargs="+", default=list(SCENE_PRESETS), choices=list(SCENE_PRESETS))
    args = parser.parse_args()
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")

    simulate_pair("tiny", seed=0)  # warm the ray-direction cache and imports
    print(f"{'preset':<10}{'rays':>8}{'s/pair':>9}{'s/cast':>9}{'points1':>9}{'ground':>8}"
          f"{'dynamic':>9}{'objects':>8}{'moving':>7}")
    for name in args.presets:
        cfg = SCENE_PRESETS[name]
        times, n1, ground, dyn, objects, moving = [], [], [], [], [], []
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            sim = simulate_pair(name, seed=seed)
            times.append(time.perf_counter() - t0)
            n1.append(sim.pair.pc1.shape[0])
            ground.append(sim.pair.ground1.mean())
            dyn.append(int(sim.pair.dynamic.sum()))
            objects.append(sim.moving.size)
            moving.append(int(sim.moving.sum()))
        surfaces = draw_scene(name, seed=0).surfaces(1)
        t0 = time.perf_counter()
        cast_rays(cfg.lidar, surfaces)
        t_cast = time.perf_counter() - t0
        rays = cfg.lidar.beams * cfg.lidar.n_columns
        print(f"{name:<10}{rays:>8}{np.mean(times):>9.3f}{t_cast:>9.3f}{np.mean(n1):>9.0f}{np.mean(ground):>8.2f}"
              f"{np.mean(dyn):>9.0f}{np.mean(objects):>8.1f}{np.mean(moving):>7.1f}")


if __name__ == "__main__":
    main()
