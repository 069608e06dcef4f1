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
from web_helpers import TEST_TOKEN, make_project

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
    app = create_app(Settings(projects_dir=tmp_path / "projects", viser_port=0, label_engine="inline", token=TEST_TOKEN))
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


def _view(page) -> dict:
    """The page's own 3D view, as the API reports it."""
    return page.evaluate("fetch('/api/viewer/views/' + document.body.dataset.view).then(r => r.json())")


def test_review_walkthrough(browser, server):
    base, root = server
    shutil.rmtree(ARTIFACTS / "e2e", ignore_errors=True)
    (ARTIFACTS / "e2e").mkdir(parents=True)
    page = browser.new_page(viewport={"width": 1100, "height": 720})
    page.set_default_timeout(30_000)

    # Project page: counts by status and the pairs table, worst quality first.
    t0 = time.perf_counter()
    page.goto(f"{base}/projects/demo?token={TEST_TOKEN}")
    page.wait_for_selector("body[data-ready='1']")
    load_s = time.perf_counter() - t0
    # The link with the token logs the browser in: an HttpOnly, SameSite=Strict cookie, and the
    # token gone from the address bar.
    assert "token" not in page.evaluate("location.href")
    cookie = next(c for c in page.context.cookies() if c["name"] == "sfl_token")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and cookie["value"] == TEST_TOKEN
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
    # The fit panel says what the next-scan step did.
    assert "next scan\n1 slow mover (2 found against it, 1 contradicted by the pair)" in page.locator("#fit").inner_text()
    # The box list: every kept box of the fit, the worst first.
    page.wait_for_selector("#boxes tr.box-row")
    boxes = page.evaluate("fetch(location.pathname.replace('/projects/', '/api/projects/') + '/boxes').then(r => r.json())")
    assert page.locator("#boxes tr.box-row").count() == len(boxes["boxes"]) > 0
    assert page.locator("#boxes tr.box-row").first.get_attribute("data-box") == str(boxes["boxes"][0]["box"])
    # The readable default leaves the source and the preview off; switch them on to see every layer.
    shown = _view(page)["display"]
    assert shown["layers"]["source"] is False and shown["layers"]["preview"] is False and shown["layers"]["warped"]
    page.evaluate("fetch('/api/viewer/views/' + document.body.dataset.view + '/display', {method: 'PUT',"
                  " headers: {'content-type': 'application/json'}, body: JSON.stringify({layers: {source: true, preview: true}})})")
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
    stamp = _view(page)["preview"]["drawn_at"]
    number.fill("1")
    number.press("Enter")
    deadline = time.monotonic() + 20
    while True:
        viewer = _view(page)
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
    # Clicking a box in the list points the 3D view's camera at it (and the browser's camera reports it back).
    page.locator("#boxes tr.box-row").first.click()
    page.wait_for_selector("#boxes tr.box-row.selected")
    deadline = time.monotonic() + 10
    while (_view(page)["focus"] or {}).get("box") != boxes["boxes"][0]["box"]:
        assert time.monotonic() < deadline, "the box was not focused"
        time.sleep(0.1)
    focus = _view(page)["focus"]
    assert focus["look_at"] == pytest.approx(boxes["boxes"][0]["centre"])
    _until(lambda: np.allclose(_view(page)["cameras"][0]["look_at"], focus["look_at"], atol=0.05),
           lambda: f"the browser's camera does not look at the box: {_view(page)['cameras']}")
    # Selecting in 3D: the box the camera looks at is under the middle of the canvas.
    page.evaluate("fetch('/api/viewer/views/' + document.body.dataset.view + '/select', {method: 'POST',"
                  " headers: {'content-type': 'application/json'}, body: JSON.stringify({box: null})})")
    frame.get_by_role("button", name="Select a box in 3D").click()
    canvas = frame.locator("canvas[data-engine]").first
    bb = canvas.bounding_box()
    canvas.click(position={"x": bb["width"] / 2, "y": bb["height"] / 2})
    _until(lambda: _draft(page)["selected"] == boxes["boxes"][0]["box"],
           lambda: f"the click in 3D did not select the box: {_draft(page)['selected']}")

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
    token = page.evaluate("document.body.dataset.view")
    page.reload()
    page.wait_for_selector("body[data-ready='1']")
    assert page.locator("#reviewer").input_value() == "e2e"  # the reviewer's name is remembered
    # A reload keeps the page's own view, with the slider it moved.
    assert page.evaluate("document.body.dataset.view") == token and _view(page)["sliders"]["ego_trans_m"] == 1.0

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


def _frame_text(page, text: str, timeout: float = 40.0) -> None:
    """Wait until the page's 3D frame (the viser GUI) shows ``text``."""
    page.frame_locator("#viewer").get_by_text(text).first.wait_for(timeout=timeout * 1000)


def test_two_reviewers_on_two_pairs_each_see_their_own(browser, server):
    """The data-integrity check: two reviewers (two browser contexts) open two pairs; each 3D view
    shows its own pair and GUI, a layer one reviewer unticks stays ticked for the other, and each
    decision is recorded for the pair (and fit) that reviewer saw."""
    base, root = server
    t0 = time.perf_counter()
    pages = []
    for pair_id in (1, 2):
        ctx = browser.new_context(viewport={"width": 900, "height": 600})
        page = ctx.new_page()
        page.set_default_timeout(40_000)
        page.goto(f"{base}/projects/demo/pairs/{pair_id}?token={TEST_TOKEN}")
        page.wait_for_selector("body[data-ready='1']")
        page.fill("#reviewer", f"reviewer{pair_id}")
        page.uncheck("#advance")
        pages.append(page)
    a, b = pages
    _frame_text(a, "demo / pair 1")
    _frame_text(b, "demo / pair 2")
    va, vb = _view(a), _view(b)
    assert va["view"] != vb["view"] and va["pair_id"] == 1 and vb["pair_id"] == 2
    assert va["tabs"] == 1 and vb["tabs"] == 1
    # Reviewer A unticks "Target" in their own 3D panel; B's stays ticked.
    target = a.frame_locator("#viewer").get_by_role("checkbox", name="Target")
    target.uncheck()
    deadline = time.monotonic() + 20
    while _view(a)["display"]["layers"]["target"]:
        assert time.monotonic() < deadline, "A's layer toggle never reached its view"
        time.sleep(0.1)
    assert _view(b)["display"]["layers"]["target"] is True
    assert b.frame_locator("#viewer").get_by_role("checkbox", name="Target").is_checked()
    # Each decision lands on the pair its reviewer saw, naming the fit shown.
    with Store.open(root) as store:
        fits = {pid: store.pairs.get(pid)["fit_id"] for pid in (1, 2)}
    a.click("#accept")
    a.wait_for_selector("body[data-decision='accept']")
    b.click("#reject")
    b.wait_for_selector("body[data-decision='reject']")
    with Store.open(root) as store:
        ra, rb = store.reviews.select(1)[0], store.reviews.select(2)[0]
    assert (ra["decision"], ra["reviewer"], ra["fit_id"]) == ("accept", "reviewer1", fits[1])
    assert (rb["decision"], rb["reviewer"], rb["fit_id"]) == ("reject", "reviewer2", fits[2])
    a.screenshot(path=str(ARTIFACTS / "two-reviewers-a.png"))
    b.screenshot(path=str(ARTIFACTS / "two-reviewers-b.png"))
    print(f"two-reviewer check: {time.perf_counter() - t0:.1f} s")
    for page in pages:
        page.context.close()


def _gui_inputs(frame, label: str):
    """The number inputs of the viser GUI control labelled ``label`` (one, or three for a vector)."""
    return frame.locator(f"xpath=//label[normalize-space(.)='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
                         "//input[contains(@class,'mantine-NumberInput-input')]")


def _draft(page) -> dict:
    return page.evaluate("fetch('/api/viewer/views/' + document.body.dataset.view + '/draft').then(r => r.json())")


def _until(fn, what: str, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while True:
        got = fn()
        if got:
            return got
        assert time.monotonic() < deadline, what() if callable(what) else what
        time.sleep(0.2)


def test_a_missed_mover_is_added_in_the_browser_fitted_accepted_and_exported(browser, server):
    """Correct, don't reject: delete a mover's box (so the labels miss it), then add a box around it
    in the 3D view's panel, size and turn it with the number fields, fit its motion, save, accept
    and export: the exported flow on the object's rows is within 5 cm of the truth, and every
    earlier revision is still in the store."""
    from sfl_core.synthetic import simulate_pair

    base, root = server
    sim = simulate_pair("tiny", seed=1)  # pair 1 of the project
    t0 = time.perf_counter()
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    page.set_default_timeout(40_000)
    page.goto(f"{base}/projects/demo/pairs/1?token={TEST_TOKEN}")
    page.wait_for_selector("body[data-ready='1']")
    page.fill("#reviewer", "editor")
    page.uncheck("#advance")
    load_s = time.perf_counter() - t0
    frame = page.frame_locator("#viewer")
    frame.get_by_text("demo / pair 1").first.wait_for()
    first = _draft(page)
    box = max(first["boxes"], key=lambda b: b["n_points"])
    k = box["box"]
    rows = (sim.pair.instances == k) & ~sim.pair.ground1 & np.isfinite(sim.pair.pc1).all(axis=1)
    assert rows.sum() > 100
    # Select the box in the list (the camera turns to it), delete it in the 3D panel, save: the labels miss it.
    page.locator(f"#boxes tr.box-row[data-box='{k}']").click()
    _until(lambda: _draft(page)["selected"] == k, "the box was not selected")
    frame.get_by_role("button", name="Delete").click()
    _until(lambda: (_draft(page)["draft"] or {}).get("n_ops") == 1, "the delete did not reach the view")
    page.wait_for_selector("body[data-edits='1']")
    page.click("#save-edits")
    page.wait_for_function("document.getElementById('notice').textContent.includes('Saved edits as fit')")
    missed = _draft(page)
    assert missed["draft"] is None and all(b["box"] != k for b in missed["boxes"])
    # Add a box at the view centre (the camera still looks at the lost mover), size and turn it, fit its motion.
    t1 = time.perf_counter()
    frame.get_by_role("button", name="Add at the view centre").click()
    added = _until(lambda: (d := _draft(page))["box"] is not None and d["draft"] and d, "no box was added")
    new = added["box"]["box"]
    assert np.hypot(*(np.array(added["box"]["centre"][:2]) - box["centre"][:2])) < 0.5, added["box"]
    size = _gui_inputs(frame, "Size l/w/h (m)")

    def shown(i):
        try:
            return float(size.nth(i).input_value())
        except ValueError:
            return float("nan")

    # The panel shows the added box before anyone types into it: typed sooner, the panel's own
    # refresh for the new box lands after the first field and puts its template size back (a lost
    # length, about one run in three).
    _until(lambda: all(abs(shown(i) - added["box"]["size"][i]) < 0.01 for i in range(3)),
           lambda: f"the panel does not show the added box: {[shown(i) for i in range(3)]}, {added['box']}")
    for i, v in enumerate(box["size"]):
        size.nth(i).fill(f"{v + 0.3:.2f}")
        size.nth(i).press("Enter")
        _until(lambda: abs(_draft(page)["box"]["size"][i] - round(v + 0.3, 2)) < 0.006,
               lambda: f"size {i} was not set: {_draft(page)['box']}")
    heading = _gui_inputs(frame, "Heading (deg)")
    heading.fill(f"{np.degrees(box['yaw']):.1f}")
    heading.press("Enter")
    _until(lambda: abs(_draft(page)["box"]["yaw"] - box["yaw"]) < 0.01,
           lambda: f"the heading was not set: {box}, {_draft(page)['box']}, {_draft(page)['draft']['ops']}")
    t_fit = time.perf_counter()
    frame.get_by_role("button", name="Fit motion").click()
    fitted = _until(lambda: (d := _draft(page))["draft"]["ops"][-1]["op"] == "fit_motion" and d, "no fit")
    fit_s = time.perf_counter() - t_fit
    mine = next(b for b in fitted["boxes"] if b["box"] == new)
    assert mine["epe"] < 0.05, mine
    page.click("#save-edits")
    page.wait_for_function("document.getElementById('notice').textContent.includes('Saved edits as fit')")
    edit_s = time.perf_counter() - t1
    page.wait_for_selector("body[data-edits='0']")
    page.click("#accept")
    _until(lambda: page.evaluate("document.body.dataset.decision") == "accept",
           lambda: f"not accepted: {page.locator('#error').inner_text()!r}")
    # The pair's history on the page: the automatic fit and the two edited revisions, the last accepted.
    page.wait_for_function("document.querySelectorAll('#revisions tr').length >= 3 && "
                           "document.querySelector('#revisions tr').textContent.includes(' A')")
    history = page.locator("#revisions").inner_text()
    assert history.count("edited") == 2 and "auto" in history and "editor" in history, history
    # Export the accepted pair with no augmentation and every row; compare with the truth.
    job = page.evaluate("fetch('/api/projects/demo/exports', {method: 'POST', headers: {'content-type': 'application/json'},"
                        " body: JSON.stringify({name: 'edited', augment: 'none', points: 'all'})}).then(r => r.json())")
    _until(lambda: page.evaluate(f"fetch('/api/projects/demo/jobs/{job['id']}').then(r => r.json())")["state"] == "done",
           "the export did not finish")
    with np.load(root / "exports" / "edited" / "000001_000.npz") as z:
        exported_rows, flow = z["rows"], z["flow"]
    on_object = rows[exported_rows]
    epe = np.linalg.norm(flow[on_object] - sim.pair.flow[exported_rows[on_object]], axis=1)
    assert on_object.sum() > 100 and epe.mean() < 0.05, (on_object.sum(), epe.mean())
    with Store.open(root) as store:
        revisions = {f["id"]: f for f in store.fits.select(1)}
        pair = store.pairs.get(1)
        review = store.reviews.select(1)[0]
    saved = revisions[pair["fit_id"]]
    deleted = revisions[saved["parent_fit_id"]]
    original = revisions[deleted["parent_fit_id"]]
    assert saved["origin"] == deleted["origin"] == "edited" and original["origin"] == "auto"
    assert [op["op"] for op in saved["edit_log"]][-1] == "fit_motion" and saved["author"] == "editor"
    assert pair["status"] == "accepted" and review["fit_id"] == saved["id"]
    page.screenshot(path=str(ARTIFACTS / "edit-missed-mover.png"))
    print(f"edit walk: page load {load_s:.1f} s, add + size + turn + fit + save {edit_s:.1f} s "
          f"(fit motion click to result {fit_s:.2f} s), exported EPE on the object {epe.mean():.4f} m")
    page.close()
