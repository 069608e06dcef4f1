"""Box editing in the 3D view: edit-to-scene latency at full resolution, fit-motion time, the
review page's load with 60 boxes, and two reviewers on two pairs.

1. A view of a synthetic ``benchmark`` pair at full resolution (about 126k source rows) with an
   oracle fit; a websocket client of that view (as a review page's frame connects, rendering
   nothing) times each edit from the call to the arrival of the redrawn ``/pair/warped`` cloud:
   typed motions (``set_motion``), box moves (``set_box``) and undo. The view's own time (edit,
   live quality over all rows, box list, message build) is printed beside it.
2. ``fit_motion`` on every moving box of that pair (the reviewer's box held; robust point-to-plane
   ICP against the full target), with the EPE of the box's rows before (its motion typed 0.4 m
   wrong) and after. ``--preset av2``: the same on the real Argoverse 2 pair of ``../shared/data``
   with the labeller's own fit (its box EPE then measures the labels, not only the edit).
3. With Debian's chromium and Playwright: a project whose pair has 60 kept boxes; the review page
   from navigation to the filled box list, and to the 3D panel showing the pair (5 loads); then
   two browser contexts on two pairs, checking each 3D view shows its own pair.

    .venv/bin/python benchmarks/web_edit.py [--trials 20] [--preset benchmark]

Times are warm (in process, after one untimed edit); imports and the KD-tree of the target,
built on the first edit, are outside them and printed on their own.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from web_common import LAUNCH_ARGS, TOKEN, ViserProbe, oracle_scene, playwright_or_none, served


def _stats(xs) -> str:
    xs = np.asarray(xs)
    return f"median {statistics.median(xs):.0f} ms, p95 {np.percentile(xs, 95):.0f} ms, max {xs.max():.0f} ms"


def av2_scene():
    """The Argoverse 2 pair of ``../shared/data`` with the labeller's own fit (preset
    ``argoverse2``), as a view shows it; None when the data is absent."""
    from real_pairs import DATA

    from app.web.viewer import PairScene
    from sfl_core.io import load_pair
    from sfl_core.labeller.config import resolve_labeller_config
    from sfl_core.pipeline import estimate

    folder = DATA / "av2-api" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    if not folder.is_dir():
        return None
    pair = load_pair(folder)
    fit = estimate(pair, resolve_labeller_config("argoverse2"))
    return PairScene(project="bench", pair_id=1, name="av2 7fab2350", pc1=pair.pc1, pc2=pair.pc2, fit=fit, fit_id=1,
                     ground1=fit.ground1, gt_flow=pair.flow)


def edit_latency(preset: str, trials: int) -> None:
    from app.web.viewer import Viewer
    from sfl_core.labeller.flow import box_motion

    if preset == "av2":
        scene = av2_scene()
        if scene is None:
            print("av2: ../shared/data/av2-api is absent, skipped")
            return
    else:
        _, scene = oracle_scene(preset)
    viewer = Viewer(port=0)
    viewer.start()
    try:
        view = viewer.open_view("bench", 1, scene=scene)
        probe = ViserProbe(viewer.port, path=view.path)
        probe.wait_gui("Selected box")
        time.sleep(1.0)
        fit = scene.fit
        boxes = np.flatnonzero(fit.kept & (fit.box_points > 50))
        k = int(boxes[0])
        t = time.perf_counter()
        view.edit([{"op": "set_dynamic", "box": k}])  # first edit: builds the target's KD-tree
        first = time.perf_counter() - t
        kinds: dict[str, list[float]] = {"set_motion": [], "set_box": [], "undo": []}
        server: dict[str, list[float]] = {key: [] for key in kinds}
        base = box_motion(fit.ego_T, fit.boxes[k], fit.box_T[k])
        for i in range(trials):
            for kind in kinds:
                if kind == "set_motion":
                    op = {"op": "set_motion", "box": k, "dx": float(base[1] + 0.02 * (i + 1)), "dy": float(base[2]),
                          "dyaw": float(base[0])}
                    call = lambda: view.edit([op])  # noqa: E731
                elif kind == "set_box":
                    op = {"op": "set_box", "box": k, "x": float(fit.boxes[k, 0] + 0.01 * (i + 1))}
                    call = lambda: view.edit([op])  # noqa: E731
                else:
                    call = view.undo
                sent = time.perf_counter()
                out = call()
                got = probe.wait_node("/pair/warped", after=sent)
                kinds[kind].append(1000 * (got - sent))
                server[kind].append(1000 * out["seconds"])
                time.sleep(0.1)
        n = len(scene.pc1)
        print(f"edit -> redrawn /pair/warped message, {scene.name} ({preset}) at full resolution ({n} source rows, "
              f"{len(scene.pc2)} target rows), {trials} trials each, warm (first edit {1000 * first:.0f} ms with the "
              f"target's KD-tree):")
        for kind in kinds:
            print(f"  {kind:<10} {_stats(kinds[kind])}; in the view (edit + quality + box list) "
                  f"median {statistics.median(server[kind]):.0f} ms")
        worst = max(np.percentile(v, 95) for v in kinds.values())
        print(f"  target <= 200 ms: {'met' if worst <= 200 else 'NOT met'} (worst p95 {worst:.0f} ms)")
        probe.close()

        # Fit motion on every moving box, its motion typed 0.4 m wrong first.
        from sfl_core.labeller.edit import edit_fit

        times, before, after = [], [], []
        t = time.perf_counter()
        edit_fit(fit, scene.pc1, [{"op": "fit_motion", "box": int(boxes[-1])}], target=scene.pc2)
        cold = time.perf_counter() - t  # the first call imports open3d's normals and warms the KD-trees
        for k in boxes:
            k = int(k)
            rows = fit.point_box == k
            m = box_motion(fit.ego_T, fit.boxes[k], fit.box_T[k])
            wrong = edit_fit(fit, scene.pc1, [{"op": "set_motion", "box": k, "dx": float(m[1] + 0.4),
                                               "dy": float(m[2] - 0.2), "dyaw": float(m[0])}])
            t = time.perf_counter()
            fixed = edit_fit(wrong, scene.pc1, [{"op": "fit_motion", "box": k}], target=scene.pc2)
            times.append(1000 * (time.perf_counter() - t))
            ok = rows & np.isfinite(scene.gt_flow).all(axis=1)
            before.append(float(np.linalg.norm(wrong.flow[ok] - scene.gt_flow[ok], axis=1).mean()))
            after.append(float(np.linalg.norm(fixed.flow[ok] - scene.gt_flow[ok], axis=1).mean()))
        print(f"fit_motion on {len(boxes)} moving boxes (rows {int(fit.box_points[boxes].min())}-"
              f"{int(fit.box_points[boxes].max())}): {_stats(times)}; box EPE {np.median(before):.3f} m typed wrong -> "
              f"{np.median(after):.4f} m fitted (medians; worst after {max(after):.4f} m); warm, the first call in the process "
              f"{1000 * cold:.0f} ms")
    finally:
        viewer.stop()


def _project(root: Path, n_boxes: int) -> None:
    """A project of two tiny synthetic pairs; pair 1's fit has ``n_boxes`` kept boxes."""
    from web_helpers import make_project, record_fit  # noqa: F401  (tests/ on the path below)

    make_project(root.parent, root.name, n_pairs=2, labelled=2)
    from app.editing import edit_pair
    from app.store import Store

    with Store.open(root) as store:
        fit = store.pairs.get(1)["fit_id"]
        n_have = store.fits.get(fit)["n_kept"]
        rng = np.random.default_rng(0)
        ops = [{"op": "add_box", "template": "pedestrian", "x": float(x), "y": float(y)}
               for x, y in rng.uniform(-25, 25, (max(0, n_boxes - n_have), 2))]
        edit_pair(store, 1, base_fit_id=fit, ops=ops, author="bench")


def browser(n_boxes: int) -> None:
    sync_playwright = playwright_or_none()
    if sync_playwright is None:
        return
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from app.web.main import create_app
    from app.web.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        projects = Path(tmp) / "projects"
        _project(projects / "demo", n_boxes)
        app = create_app(Settings(projects_dir=projects, viser_port=0, token=TOKEN))
        with served(app) as base:
            with sync_playwright() as p:
                b = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=LAUNCH_ARGS)
                page = b.new_page(viewport={"width": 1200, "height": 850})
                page.goto(f"{base}/projects/demo?token={TOKEN}")  # the printed link: sets the access cookie
                lists, panels = [], []
                for _ in range(5):
                    t = time.perf_counter()
                    page.goto(f"{base}/projects/demo/pairs/1")
                    page.wait_for_selector("body[data-ready='1']")
                    page.wait_for_function(f"document.querySelectorAll('#boxes tr.box-row').length === {n_boxes}")
                    lists.append(time.perf_counter() - t)
                    page.frame_locator("#viewer").get_by_text("demo / pair 1").first.wait_for(timeout=60_000)
                    panels.append(time.perf_counter() - t)
                page.close()
                print(f"review page with {n_boxes} kept boxes (headless chromium, software WebGL): to the filled box "
                      f"list median {1000 * statistics.median(lists):.0f} ms, to the 3D panel showing the pair "
                      f"{1000 * statistics.median(panels):.0f} ms (5 loads; runs "
                      f"{', '.join(f'{x:.1f}' for x in panels)} s)")
                t = time.perf_counter()
                pages = []
                for pid in (1, 2):
                    pg = b.new_context(viewport={"width": 900, "height": 600}).new_page()
                    pg.goto(f"{base}/projects/demo/pairs/{pid}?token={TOKEN}")
                    pg.wait_for_selector("body[data-ready='1']")
                    pages.append(pg)
                ok = True
                for pid, pg in zip((1, 2), pages):
                    pg.frame_locator("#viewer").get_by_text(f"demo / pair {pid}").first.wait_for(timeout=60_000)
                    view = pg.evaluate("fetch('/api/viewer/views/' + document.body.dataset.view).then(r => r.json())")
                    ok &= view["pair_id"] == pid and view["tabs"] == 1
                print(f"two reviewers on two pairs (two browser contexts): each 3D view shows its own pair: {ok} "
                      f"({time.perf_counter() - t:.1f} s for both pages)")
                b.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--preset", default="benchmark", help="a synthetic preset, or av2 for the real Argoverse 2 pair "
                    "with the labeller's fit")
    ap.add_argument("--boxes", type=int, default=60)
    ap.add_argument("--no-browser", action="store_true")
    args = ap.parse_args()
    edit_latency(args.preset, args.trials)
    if not args.no_browser:
        browser(args.boxes)


if __name__ == "__main__":
    main()
