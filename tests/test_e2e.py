"""End to end in a real browser: Debian's chromium (headless, SwiftShader WebGL) driven by
Playwright against a live server. Screenshots go to ``test-artifacts/`` (git-ignored).

Software WebGL keeps both cores busy while a 3D page is open, so this is one short walk through
the tool: project page, review view (3D canvas rendered with the layer colours), a noise slider
set through its number box changes the preview, accept (button) and reject (key), export from the
project page, files checked on disk.
"""

from __future__ import annotations

import io
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from web_helpers import make_project

from app.store import Store
from app.web.viewer import LAYER_COLOURS

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    pytest.importorskip("PIL")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=LAUNCH_ARGS)
        yield b
        b.close()


@pytest.fixture
def server(tmp_path):
    """A live web tool on a free port, serving a tiny project (pairs 1-2 labelled, 3 new)."""
    import uvicorn

    from app.web.main import create_app
    from app.web.settings import Settings

    root = make_project(tmp_path / "projects", "demo", n_pairs=3, labelled=2)
    app = create_app(Settings(projects_dir=tmp_path / "projects", viser_port=0, label_engine="inline"))
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    srv = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not srv.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}", root
    srv.should_exit = True
    thread.join(timeout=15)
    sock.close()


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def _colour_share(img: np.ndarray, rgb, tol: int = 10) -> int:
    return int((np.abs(img - np.array(rgb, np.int16)).max(axis=2) <= tol).sum())


def _canvas_box(frame) -> tuple[int, int]:
    """Width of the 3D canvas left of the docked GUI panel, in the frame's pixels."""
    return int(frame.locator("canvas").first.bounding_box()["width"])


def _wait_path(page, path: str, timeout: float = 20.0) -> None:
    """Wait until the page's location is ``path`` (read in the page: ``page.url`` lags behind
    while software WebGL keeps the browser busy)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if page.evaluate("location.pathname") == path:
                return
        except Exception:  # the page is between two documents
            pass
        assert time.monotonic() < deadline, f"the page did not go to {path}"
        time.sleep(0.1)


def test_review_walkthrough(browser, server):
    base, root = server
    shutil.rmtree(ARTIFACTS / "e2e", ignore_errors=True)
    (ARTIFACTS / "e2e").mkdir(parents=True)
    page = browser.new_page(viewport={"width": 1100, "height": 720})
    page.set_default_timeout(30_000)

    # Project page: counts by status and the pairs table, worst quality first.
    t0 = time.perf_counter()
    page.goto(f"{base}/projects/demo")
    page.wait_for_selector("body[data-ready='1']")
    load_s = time.perf_counter() - t0
    assert page.locator(".card[data-status='labelled'] .n").inner_text() == "2"
    assert page.locator("tr.row").count() == 3
    page.screenshot(path=str(ARTIFACTS / "e2e" / "project.png"))
    worst = int(page.locator("tr.row").first.get_attribute("data-pair"))

    # Review view: the 3D canvas shows the layers in their colours.
    page.locator("tr.row").first.locator("a.pair").click()
    page.wait_for_selector("body[data-ready='1']")
    # The quality panel shows the Argoverse 2 challenge metric of a pair with classes.
    scores = page.locator("#scores").inner_text()
    assert "mDyn (AV2)" in scores and "three-way FD / FS / BS" in scores, scores
    # The box list: every kept box of the fit, the worst first.
    page.wait_for_selector("#boxes tr.box-row")
    boxes = page.evaluate("fetch(location.pathname.replace('/projects/', '/api/projects/') + '/boxes').then(r => r.json())")
    assert page.locator("#boxes tr.box-row").count() == len(boxes["boxes"]) > 0
    assert page.locator("#boxes tr.box-row").first.get_attribute("data-box") == str(boxes["boxes"][0]["box"])
    # Clicking a box in the list points the 3D view's camera at it.
    page.locator("#boxes tr.box-row").first.click()
    page.wait_for_selector("#boxes tr.box-row.selected")
    deadline = time.monotonic() + 10
    while (page.evaluate("fetch('/api/viewer').then(r => r.json())")["focus"] or {}).get("box") != boxes["boxes"][0]["box"]:
        assert time.monotonic() < deadline, "the box was not focused"
        time.sleep(0.1)
    focus = page.evaluate("fetch('/api/viewer').then(r => r.json())")["focus"]
    assert focus["views"] >= 1 and focus["look_at"] == pytest.approx(boxes["boxes"][0]["centre"])
    # The readable default leaves the source and the preview off; switch them on to see every layer.
    shown = page.evaluate("fetch('/api/viewer').then(r => r.json())")["display"]
    assert shown["layers"]["source"] is False and shown["layers"]["preview"] is False and shown["layers"]["warped"]
    page.evaluate("fetch('/api/viewer/display', {method: 'PUT', headers: {'content-type': 'application/json'},"
                  " body: JSON.stringify({layers: {source: true, preview: true}})})")
    frame = page.frame_locator("#viewer")
    number = frame.locator("xpath=//label[normalize-space(.)='Ego translation noise (m)']"
                           "/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
                           "//input[contains(@class,'mantine-NumberInput-input')]")
    number.wait_for()
    iframe = page.locator("#viewer")
    deadline = time.monotonic() + 40
    while True:
        shot = _pixels(iframe.screenshot())
        cloud = shot[:, : _canvas_box(frame) - 10]
        found = {k: _colour_share(cloud, LAYER_COLOURS[k]) for k in ("source", "target", "warped", "preview")}
        if min(found.values()) > 30:
            break
        assert time.monotonic() < deadline, f"layer colours never appeared in the 3D view: {found}"
        time.sleep(0.5)
    page.screenshot(path=str(ARTIFACTS / "e2e" / "review.png"))
    before = cloud

    # A noise slider set through its number box regenerates the preview.
    stamp = page.evaluate("fetch('/api/viewer').then(r => r.json()).then(v => v.preview.drawn_at)")
    number.fill("1")
    number.press("Enter")
    deadline = time.monotonic() + 20
    while True:
        viewer = page.evaluate("fetch('/api/viewer').then(r => r.json())")
        if viewer["preview"]["drawn_at"] != stamp:
            break
        assert time.monotonic() < deadline, "the preview was not regenerated"
        time.sleep(0.1)
    assert viewer["sliders"]["ego_trans_m"] == 1.0
    purple = np.array(LAYER_COLOURS["preview"], np.int16)
    deadline = time.monotonic() + 20
    while True:
        after = _pixels(iframe.screenshot())[:, : before.shape[1]]
        changed = np.abs(after - before).max(axis=2) > 30
        was_or_is_preview = (np.abs(before - purple).max(axis=2) <= 10) | (np.abs(after - purple).max(axis=2) <= 10)
        if (changed & was_or_is_preview).sum() > 200:
            break
        assert time.monotonic() < deadline, "the preview did not change on screen"
        time.sleep(0.5)
    page.screenshot(path=str(ARTIFACTS / "e2e" / "review-preview.png"))

    # Re-labelled behind the page's back: Accept names the fit it showed and is refused, and
    # the page says so; after a reload the decision goes through.
    from web_helpers import record_fit

    from sfl_core.synthetic import simulate_pair

    with Store.open(root) as store:
        shown = store.pairs.get(worst)["fit_id"]
        record_fit(store, worst, simulate_pair("tiny", seed=worst))
    page.fill("#reviewer", "e2e")
    page.click("#accept")
    page.wait_for_function("document.getElementById('error').textContent.includes('changed since you looked')")
    assert f"you judged fit #{shown}" in page.locator("#error").inner_text()
    with Store.open(root) as store:
        assert store.reviews.select(worst) == [] and store.pairs.get(worst)["status"] == "labelled"
    page.reload()
    page.wait_for_selector("body[data-ready='1']")
    assert page.locator("#reviewer").input_value() == "e2e"  # the reviewer's name is remembered

    # Accept with the button; the page moves on to the next pair, which the "r" key rejects.
    page.click("#accept")
    _wait_path(page, f"/projects/demo/pairs/{3 - worst}")
    page.wait_for_selector("body[data-ready='1']")
    page.locator("aside h2").first.click()  # focus the page, not the 3D frame
    page.keyboard.press("r")
    page.wait_for_selector("body[data-decision='reject']")
    with Store.open(root) as store:
        assert store.pairs.get(worst)["status"] == "accepted"
        assert store.pairs.get(3 - worst)["status"] == "rejected"
        assert store.reviews.select(worst)[0]["reviewer"] == "e2e"

    # Export the approved pair from the project page and check the files.
    page.goto(f"{base}/projects/demo")
    page.wait_for_selector("body[data-ready='1']")
    page.fill("#export-name", "from-ui")
    page.click("#export-approved")
    page.wait_for_selector(".job[data-state='done']")
    page.wait_for_selector("#exports [data-export]")
    page.screenshot(path=str(ARTIFACTS / "e2e" / "project-exported.png"))
    out = root / "exports" / "from-ui"
    assert sorted(p.name for p in out.iterdir()) == [f"{worst:06d}_000.npz", "manifest.json"]
    with np.load(out / f"{worst:06d}_000.npz") as z:
        assert z["pc1"].shape == (8192, 3) and np.array_equal(z["flow"], z["pc2"] - z["pc1"])
    assert load_s < 10
