"""Slider-to-scene latency of the augmentation preview (8192 points; target < 200 ms).

A view of a ``default`` synthetic pair (about 55k points) with an oracle fit; a websocket client
of that view (as a review page's frame connects) that renders nothing moves the "Box translation noise (m)" slider as a browser does and
times the arrival of the redrawn ``/pair/preview`` cloud. This is the whole server-side path:
message in, debounce, label generation on 8192 rows, scene message out (browser drawing comes
on top). Prints median / 95th percentile / max over the trials.

    .venv/bin/python benchmarks/web_latency.py [--trials 40] [--points 8192]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from web_common import ViserProbe, oracle_scene

from app.web.viewer import PREVIEW_DEBOUNCE_S, Viewer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--points", type=int, default=8192)
    args = ap.parse_args()

    _, scene = oracle_scene("default")
    viewer = Viewer(port=0, preview_points=args.points)
    viewer.start()
    try:
        view = viewer.open_view("bench", 1, scene=scene)
        probe = ViserProbe(viewer.port, path=view.path)
        probe.wait_gui("Box translation noise (m)")
        time.sleep(1.0)  # let the initial replay arrive
        lat = []
        for k in range(args.trials):
            value = round(0.1 + 1.8 * ((k * 7) % 19) / 18, 2)
            if value == view.sliders["box_trans_m"]:
                value = round(value + 0.05, 2)
            sent = probe.send_value("Box translation noise (m)", value)
            got = probe.wait_node("/pair/preview", after=sent)
            lat.append(1000 * (got - sent))
            time.sleep(0.15)
        compute = 1000 * view.last_preview["seconds"]
        probe.close()
    finally:
        viewer.stop()
    lat = np.array(lat)
    print(f"slider -> /pair/preview message, {args.points} points, {args.trials} trials "
          f"(debounce {1000 * PREVIEW_DEBOUNCE_S:.0f} ms included):")
    print(f"  median {statistics.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms, max {lat.max():.1f} ms; "
          f"label + colours + message build {compute:.1f} ms (last trial)")
    print(f"  target < 200 ms: {'met' if np.percentile(lat, 95) < 200 else 'NOT met'}")


if __name__ == "__main__":
    main()
