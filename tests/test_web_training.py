"""Training runs and evaluations in the web tool: a project's runs and evaluations are listed with
their figures and plot, and an evaluation's network flow opens in a review page's 3D view beside
the labels (the ``network`` layer and the ``disagreement`` colouring)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from web_helpers import TEST_TOKEN, ViewerTab, api_client, make_project

from app.errors import ConflictError, InvalidArgument
from app.evaluations import (
    evaluate_run_on_project,
    evaluation_flow,
    list_evaluations,
    list_runs,
    read_evaluation,
)
from app.store import Store
from app.web.main import create_app
from app.web.settings import Settings


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """Project ``demo`` (3 tiny pairs, 2 labelled with oracle fits, accepted and exported), a tiny
    run trained on that export in ``demo/runs/tiny-run``, and its evaluation ``ev1``."""
    from app.export import ExportOptions, export_project
    from app.training import train_config, train_run

    projects = tmp_path_factory.mktemp("webtrain") / "projects"
    root = make_project(projects, "demo", n_pairs=3, labelled=2, noise=(0.0,))
    with Store.open(root) as store:
        store.reviews.add([1, 2], "accept", reviewer="ana")
        export_project(store, root / "exports" / "e1", ExportOptions(variants=2, points=512, seed=7))
    train_run([str(root / "exports" / "e1")], root / "runs" / "tiny-run", train_config("tiny"),
              val=["synthetic:tiny:60"])
    with Store.open(root) as store:
        evaluate_run_on_project(store, root / "runs" / "tiny-run", name="ev1")
    return projects


def test_an_evaluation_scores_the_network_against_truth_and_labels_and_keeps_its_flows(trained):
    root = trained / "demo"
    report = read_evaluation(root, "ev1")
    assert report["schema"] == "sfl.evaluation" and report["run_name"] == "tiny-run"
    rows = {r["pair_id"]: r for r in report["pairs"]}
    assert set(rows) == {1, 2, 3}  # every pair with a fit or a flow (all three have ground truth)
    assert rows[1]["metrics"]["flow_kind"] == "gt" and rows[1]["metrics"]["epe3d"] > 0
    assert rows[1]["labels"]["n"] > 0 and rows[3]["labels"] is None  # pair 3 has no fit
    flow = evaluation_flow(root, "ev1", 1)
    with Store.open(root) as store:
        from app.pair_io import read_fit_files, read_pair

        pair = read_pair(store.pairs.source(1))
        fit_row = store.fits.get(store.pairs.get(1)["fit_id"])
        fit, ground = read_fit_files(store.project_file(fit_row["path"]), store.project_file(fit_row["ground_path"]))
    assert flow.shape == pair.pc1.shape
    from sfl_core.metrics import evaluation_mask, scene_flow_metrics

    mask = evaluation_mask(pair.pc1, ground=pair.ground1)
    assert rows[1]["metrics"]["epe3d"] == pytest.approx(
        scene_flow_metrics(flow, pair.flow, mask=mask, dynamic=pair.dynamic)["epe3d"], rel=1e-6)
    m = evaluation_mask(pair.pc1, ground=ground) & np.isfinite(fit.flow).all(axis=1)
    assert rows[1]["labels"]["epe"] == pytest.approx(float(np.linalg.norm(flow[m] - fit.flow[m], axis=1).mean()),
                                                     rel=1e-5)
    assert report["summary"]["pairs"] == 3 and report["label_summary"]["pairs"] == 2
    with Store.open(root) as store:
        with pytest.raises(ConflictError, match="exists"):
            evaluate_run_on_project(store, root / "runs" / "tiny-run", name="ev1")
        with pytest.raises(InvalidArgument, match="folder name"):
            evaluate_run_on_project(store, root / "runs" / "tiny-run", name="../x")
    assert [e["name"] for e in list_evaluations(root)] == ["ev1"]
    runs = list_runs(root)
    assert [r["name"] for r in runs] == ["tiny-run"] and runs[0]["status"] == "done" and runs[0]["has_plot"]
    assert runs[0]["best_val"]["pairs"] == 1 and runs[0]["epochs_done"] == runs[0]["epochs"]


def test_the_api_lists_runs_and_evaluations_and_the_view_shows_the_network(trained):
    app = create_app(Settings(projects_dir=trained, viser_port=0, label_engine="inline", label_workers=1,
                              token=TEST_TOKEN))
    with api_client(app) as c:
        runs = c.get("/api/projects/demo/runs").json()["runs"]
        assert runs[0]["name"] == "tiny-run" and runs[0]["best_val"]["epe3d"] > 0
        png = c.get("/api/projects/demo/runs/tiny-run/plot.png")
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert c.get("/api/projects/demo/runs/tiny-run/metrics.csv").text.startswith("epoch,")
        assert c.get("/api/projects/demo/runs/nope/plot.png").status_code == 404
        evs = c.get("/api/projects/demo/evaluations").json()["evaluations"]
        assert evs[0]["name"] == "ev1" and evs[0]["pairs"] == 3 and evs[0]["label_summary"]["mean_epe"] > 0
        one = c.get("/api/projects/demo/evaluations/ev1").json()
        assert [p["pair_id"] for p in one["pairs"]] == [1, 2, 3] and "software" not in one
        assert c.get("/api/projects/demo/evaluations/ev9").status_code == 404

        view = c.post("/api/projects/demo/pairs/1/view", json={"view": None}).json()
        with ViewerTab(app.state.web.viewer, view["path"]) as tab:
            url = f"/api/viewer/views/{view['view']}"
            res = c.put(f"{url}/display", json={"colour_mode": "disagreement"})
            assert res.status_code == 422  # nothing to disagree with yet
            shown = c.put(f"{url}/network", json={"evaluation": "ev1"}).json()
            assert shown["network"]["evaluation"] == "ev1" and shown["network"]["labels"]["n"] > 0
            info = c.get(url).json()
            assert "/pair/network" in info["nodes"] and info["display"]["network"]["evaluation"] == "ev1"
            v = app.state.web.viewer.view(view["view"])
            handle = tab.tab.handles["/pair/network"]
            rows = tab.tab._rows1
            flow = evaluation_flow(trained / "demo", "ev1", 1)
            ok = np.isfinite(flow[rows]).all(axis=1)
            assert np.allclose(handle.points, v.scene.pc1[rows[ok]] + flow[rows[ok]], atol=1e-5)
            assert c.put(f"{url}/display", json={"colour_mode": "disagreement"}).status_code == 200
            d = v.disagreement
            assert np.allclose(d, np.linalg.norm(flow - v.scene.fit.flow, axis=1), equal_nan=True)
            assert "network (ev1)" in tab.tab.legend.content
            assert c.put(f"{url}/network", json={"evaluation": "ev9"}).status_code == 404
            hidden = c.put(f"{url}/network", json={"evaluation": None}).json()
            assert hidden["network"] is None and hidden["colour_mode"] == "layer"
            assert "/pair/network" not in c.get(url).json()["nodes"]
        page = c.get("/projects/demo/pairs/1?evaluation=ev1")
        assert page.status_code == 200 and 'id="network-evaluation"' in page.text
        assert 'id="runs"' in c.get("/projects/demo").text
    assert json.loads((trained / "demo" / "runs" / "tiny-run" / "run.json").read_text())["status"] == "done"


@pytest.mark.browser
def test_in_the_browser_an_evaluation_opens_beside_the_labels(trained):
    """The project page lists the run (with its plot) and the evaluation; its pair link opens the
    review page with the network layer drawn in the 3D canvas."""
    import socket
    import threading
    import time

    import uvicorn
    from test_e2e import CHROMIUM, LAUNCH_ARGS, _colour_share, _pixels, _view

    from app.web.viewer.scene import LAYER_COLOURS

    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    app = create_app(Settings(projects_dir=trained, viser_port=0, label_engine="inline", token=TEST_TOKEN))
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    srv = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    while not srv.started:
        time.sleep(0.05)
    base = f"http://127.0.0.1:{sock.getsockname()[1]}"
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=LAUNCH_ARGS)
            page = browser.new_page(viewport={"width": 1100, "height": 720})
            page.set_default_timeout(40_000)
            page.goto(f"{base}/projects/demo?token={TEST_TOKEN}")
            page.wait_for_selector("body[data-ready='1']")
            assert page.locator("#runs tr[data-run='tiny-run'] img.run-plot").count() == 1
            page.wait_for_function("document.querySelector('#runs img.run-plot').naturalWidth > 0")
            page.locator("#evaluations tr[data-evaluation='ev1']").click()
            page.wait_for_selector("#evaluation-pairs tr[data-pair='1'] a")
            page.locator("#evaluation-pairs tr[data-pair='1'] a").click()
            page.wait_for_selector("body[data-network='ev1']")
            assert "network vs labels" in page.locator("#network-scores").inner_text()
            deadline = time.monotonic() + 40
            while "/pair/network" not in _view(page)["nodes"]:
                assert time.monotonic() < deadline, "the view never drew the network layer"
                time.sleep(0.2)
            frame = page.frame_locator("#viewer")
            frame.locator("canvas").first.wait_for()
            pink = 0
            while pink < 50 and time.monotonic() < deadline:
                pink = _colour_share(_pixels(frame.locator("canvas").first.screenshot()), LAYER_COLOURS["network"])
                time.sleep(0.5)
            assert pink >= 50, "no pixel of the network layer's colour in the 3D canvas"
            browser.close()
    finally:
        srv.should_exit = True
        thread.join(timeout=15)
        sock.close()


def test_sfl_evaluate_saves_an_evaluation_in_the_project(trained):
    from typer.testing import CliRunner

    from app.cli import app

    runner = CliRunner()
    root = trained / "demo"
    res = runner.invoke(app, ["evaluate", str(root / "runs" / "tiny-run"), "--project", str(root), "--ids", "1,2",
                              "--checkpoint", "last"])
    assert res.exit_code == 0, res.output
    assert "1 " in res.output and "EPE3D" in res.output and "against the labels, 2 pairs" in res.output
    assert "saved in" in res.output and (root / "evaluations" / "tiny-run-last" / "report.json").is_file()
    again = runner.invoke(app, ["evaluate", str(root / "runs" / "tiny-run"), "--project", str(root), "--ids", "1",
                                "--checkpoint", "last"])
    assert again.exit_code == 1 and "exists" in again.output and "--overwrite" in again.output
    res = runner.invoke(app, ["evaluate", str(root / "runs" / "tiny-run"), "--project", str(root), "--ids", "1",
                              "--checkpoint", "last", "--save", "one", "--json"])
    out = json.loads(res.output.strip().splitlines()[-1])
    assert out["schema"] == "sfl.evaluation" and [p["pair_id"] for p in out["pairs"]] == [1]
    bad = runner.invoke(app, ["evaluate", "zero", "--project", str(root)])
    assert bad.exit_code == 2 and "not a run folder" in bad.output
    assert runner.invoke(app, ["evaluate", "zero", "--save", "x"]).exit_code == 2
