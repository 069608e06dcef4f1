"""Live optimisation in the 3D view: scene update rate (target >= 5 /s) and how much the viewer
slows the optimiser down (target <= 20 %).

One synthetic pair is fitted repeatedly, alternating two ways: plain (no observer), and
streamed (the viewer shows the pair, the optimiser's ``on_step`` hook feeds a live session every
``LIVE_STEP_EVERY`` iterations, and a websocket client that decodes every message but renders
nothing is connected, as headless Chromium's software WebGL would take both cores). Reports the
optimiser time of each (and with the observer alone, no viewer), the slowdown on the medians
and on the fastest runs (the machine's other load shows up as slow runs of either kind), the viewer's update rate and the rate of
``/pair/warped`` messages the client received.

    .venv/bin/python benchmarks/web_live.py [--preset fast] [--scene default] [--runs 3] [--iterations N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

from web_common import ViserProbe

from app.web.jobs import LIVE_STEP_EVERY
from app.web.viewer import PairScene, Viewer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--scene", default="default")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own choice)")
    args = ap.parse_args()

    import torch

    from sfl_core.labeller.config import resolve_labeller_config
    from sfl_core.pipeline import estimate
    from sfl_core.preprocess import preprocess
    from sfl_core.synthetic import simulate_pair

    if args.threads:
        torch.set_num_threads(args.threads)
    pair = simulate_pair(args.scene, seed=1).pair
    cfg = resolve_labeller_config(args.preset)
    if args.iterations:
        cfg = replace(cfg, optimize=replace(cfg.optimize, iterations=args.iterations))
    prep = preprocess(pair, cfg.preprocess)
    viewer = Viewer(port=0)
    viewer.start()
    view = viewer.open_view("bench", 1, scene=PairScene(project="bench", pair_id=1, name="live", pc1=pair.pc1,
                                                        pc2=pair.pc2))
    probe = ViserProbe(viewer.port, path=view.path)
    time.sleep(0.5)
    estimate(pair, cfg, prepared=prep)  # warm-up (torch, KD-trees)
    plain, hook, live, rates, client_rates, updates = [], [], [], [], [], []
    try:
        for _ in range(args.runs):
            fit = estimate(pair, cfg, prepared=prep)
            plain.append(fit.timings["optimize"])
            fit = estimate(pair, cfg, prepared=prep, on_step=lambda step: None, step_every=LIVE_STEP_EVERY)
            hook.append(fit.timings["optimize"])
            session = viewer.live_session("bench", 1, total_iterations=cfg.optimize.iterations)
            fit = estimate(pair, cfg, prepared=prep, on_step=session.push, step_every=LIVE_STEP_EVERY)
            session.close()
            live.append(fit.timings["optimize"])
            rates.append(session.rate())
            updates.append(len(session.draws))
            first, last = session.draws[0], session.draws[-1]
            n = probe.count("/pair/warped", first, last + 0.05)
            client_rates.append((n - 1) / (last - first) if n > 1 and last > first else 0.0)
    finally:
        probe.close()
        viewer.stop()
    p, h, q = statistics.median(plain), statistics.median(hook), statistics.median(live)
    print(f"{args.scene} scene ({len(pair.pc1)} points), preset {args.preset}, {cfg.optimize.iterations} iterations, "
          f"{args.runs} runs each, observer every {LIVE_STEP_EVERY} iterations, {torch.get_num_threads()} torch threads:")
    print(f"  optimiser alone     {p:.2f} s (runs: {', '.join(f'{x:.2f}' for x in plain)})")
    print(f"  observer, no viewer {h:.2f} s (runs: {', '.join(f'{x:.2f}' for x in hook)})")
    print(f"  streamed to viewer  {q:.2f} s (runs: {', '.join(f'{x:.2f}' for x in live)})")
    best = min(live) / min(plain) - 1
    print(f"  slowdown {100 * (q / p - 1):+.1f} % on medians, {100 * best:+.1f} % on the fastest runs (target <= 20 %)")
    print(f"  viewer updates/s {statistics.median(rates):.1f} (median of runs; {min(updates)}-{max(updates)} updates "
          f"per run), received by the client {statistics.median(client_rates):.1f} /s (target >= 5 /s)")


if __name__ == "__main__":
    main()
