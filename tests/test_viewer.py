"""The 3D viewer on the server side: one view per review page, each browser tab (a real websocket
client of the viser server) with its own GUI and scene nodes, read back through viser's per-client
scene API; the slider preview; the live optimisation stream. No browser."""

from __future__ import annotations

import time

import numpy as np
import pytest
from web_helpers import ViewerTab, make_project, oracle_fit

from app.web.viewer import (
    EPE_STOPS,
    LAYER_COLOURS,
    MOTION_STOPS,
    PM_STOPS,
    PairScene,
    Viewer,
    box_segments,
    colour_scale,
    flow_segments,
    load_pair_scene,
    parse_view_path,
)

LAYER_NODES = {"/pair/source", "/pair/target", "/pair/warped", "/pair/boxes", "/pair/flow", "/pair/preview"}


@pytest.fixture(scope="module")
def sim():
    from sfl_core.synthetic import simulate_pair

    return simulate_pair("tiny", seed=1)


@pytest.fixture(scope="module")
def scene(sim) -> PairScene:
    fit = oracle_fit(sim, noise_m=0.05)
    p = sim.pair
    return PairScene(project="demo", pair_id=1, name=p.name or "pair", pc1=p.pc1, pc2=p.pc2, fit=fit, fit_id=1,
                     ground1=p.ground1, gt_flow=p.flow)


@pytest.fixture(scope="module")
def bare(scene) -> PairScene:
    return PairScene(project="demo", pair_id=2, name="bare", pc1=scene.pc2, pc2=scene.pc1)


@pytest.fixture
def viewer(scene, bare):
    v = Viewer(port=0, preview_points=2048, flow_vectors=300, live_rate_hz=10.0)
    scenes = {("demo", 1): scene, ("demo", 2): bare}

    def loader(project, pair_id):
        if (project, pair_id) not in scenes:
            raise LookupError(f"no pair {pair_id} in project {project}")
        return scenes[(project, pair_id)]

    v.loader = loader
    v.start()
    yield v
    v.stop()


def _node(t: ViewerTab, name: str):
    return t.tab.client.scene.get_handle_by_name(name)


def _wait(cond, timeout: float = 5.0) -> float:
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError("condition not met in time")
        time.sleep(0.002)
    return time.perf_counter() - t0


def test_colour_scale_known_values():
    c = colour_scale(np.array([0.0, 1.0, 0.5, -3.0, 7.0, np.nan]), PM_STOPS)
    assert c.dtype == np.uint8 and c.shape == (6, 3)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[1]) == (253, 231, 37) and tuple(c[2]) == (33, 145, 140)
    assert tuple(c[3]) == tuple(c[0]) and tuple(c[4]) == tuple(c[1]) and tuple(c[5]) == LAYER_COLOURS["unscored"]
    mid = colour_scale(np.array([0.075]), EPE_STOPS)[0]  # half way between the 0.05 and 0.10 stops
    assert tuple(mid) == tuple(np.round((EPE_STOPS[1, 1:] + EPE_STOPS[2, 1:]) / 2).astype(int))


def test_box_segments_wireframe_and_brackets():
    boxes = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0], [10.0, 0.0, 0.0, 2.0, 2.0, 2.0, np.pi / 2]])
    colours = np.array([[255, 0, 0], [0, 0, 255]], np.uint8)
    pts, cols = box_segments(boxes, np.array([True, False]), colours)
    assert pts.shape == (13 + 24, 2, 3) and pts.dtype == np.float32 and cols.shape == (37, 2, 3)
    lengths = np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1)
    # The dynamic box: 4 edges of 4 m, 4 of 2 m, 4 of 1 m, and a heading tick of l/2 = 2 m.
    assert sorted(np.round(lengths[:12], 5).tolist()) == [1.0] * 4 + [2.0] * 4 + [4.0] * 4
    assert lengths[12] == pytest.approx(2.0) and np.allclose(pts[12, 1], [2.0, 0.0, 0.0])
    # The static cube of side 2: 24 brackets of a quarter edge (0.5 m), all within the box.
    assert np.allclose(lengths[13:], 0.5) and np.all(np.abs(pts[13:, :, 0] - 10.0) <= 1.0 + 1e-6)
    assert (cols[:13] == (255, 0, 0)).all() and (cols[13:] == (0, 0, 255)).all()
    empty, _ = box_segments(np.zeros((0, 7)), np.zeros(0, bool), np.zeros((0, 3), np.uint8))
    assert empty.shape == (0, 2, 3)


def test_flow_segments_moving_rows_only_within_budget():
    rng = np.random.default_rng(0)
    pc1 = rng.normal(size=(1000, 3)).astype(np.float32)
    flow = np.zeros_like(pc1)
    flow[:100] = (1.0, 0.0, 0.0)
    moving = np.zeros(1000, bool)
    moving[:100] = True
    pc1[5] = np.nan
    pts, cols = flow_segments(pc1, flow, moving, budget=120)
    assert len(pts) == 99 and np.isfinite(pts).all()  # the 99 finite moving rows, no static one
    assert np.allclose(pts[:99, 1] - pts[:99, 0], (1.0, 0.0, 0.0)) and (cols[:99] == LAYER_COLOURS["flow_moving"]).all()
    few, _ = flow_segments(pc1, flow, moving, budget=30)
    assert len(few) == 30 and np.allclose(few[:, 1, 0] - few[:, 0, 0], 1.0)


def test_view_paths_round_trip():
    assert parse_view_path("/view/demo/12/abcdefgh_-12") == ("demo", 12, "abcdefgh_-12")
    assert parse_view_path("/view/my%20proj/3/abcdefghij?x=1") == ("my proj", 3, "abcdefghij")
    for bad in ("/", "", "/view/demo/1", "/view/demo/x/abcdefgh", "/view/demo/1/short", "/other/demo/1/abcdefgh"):
        assert parse_view_path(bad) is None, bad


def test_port_zero_is_read_back_and_each_tab_draws_its_own_pair(viewer, scene, bare):
    assert viewer.port > 0 and viewer.url == f"http://127.0.0.1:{viewer.port}/"
    a = viewer.open_view("demo", 1)
    assert a.node_names() == [] and a.last_preview["n_points"] == 2048  # nothing drawn before a tab connects
    with ViewerTab(viewer, a.path) as ta:
        assert set(a.node_names()) == LAYER_NODES
        src = _node(ta, "/pair/source")
        finite = np.isfinite(scene.pc1).all(axis=1)
        assert src.precision == "float32" and src.points.dtype == np.float32 and len(src.points) == finite.sum()
        assert np.array_equal(src.points, scene.pc1[finite])  # float32 kept exactly
        assert (src.colors == LAYER_COLOURS["source"]).all()
        warped = _node(ta, "/pair/warped")
        want = (scene.pc1 + scene.fit.flow)[finite & np.isfinite(scene.fit.flow).all(axis=1)]
        assert np.allclose(warped.points, want)
        dyn = scene.fit.motion_prob >= 0.8
        assert _node(ta, "/pair/boxes").points.shape == (13 * dyn.sum(), 2, 3)  # dynamic boxes in one node

        # A second reviewer opens a pair without a fit: their tab shows it, the first tab keeps its own.
        b = viewer.open_view("demo", 2)
        assert b.token != a.token and b.path.startswith("/view/demo/2/")
        with ViewerTab(viewer, b.path) as tb:
            assert set(b.node_names()) == {"/pair/source", "/pair/target"} and b.last_preview is None
            assert len(_node(tb, "/pair/source").points) == np.isfinite(bare.pc1).all(axis=1).sum()
            assert _node(tb, "/pair/warped") is None
            assert set(a.node_names()) == LAYER_NODES and np.array_equal(_node(ta, "/pair/source").points,
                                                                          scene.pc1[finite])
            assert "pair 1" in ta.tab.pair_md.content and "pair 2" in tb.tab.pair_md.content
            assert {v["pair_id"]: v["tabs"] for v in viewer.info()["views"]} == {1: 1, 2: 1}
        _wait(lambda: not b.tabs)
    # Nothing is drawn in viser's shared scene: a tab only ever sees its own view's nodes.
    assert all(viewer.server.scene.get_handle_by_name(n) is None for n in LAYER_NODES)


def test_two_views_keep_their_own_display_sliders_and_camera(viewer, scene):
    a, b = viewer.open_view("demo", 1), viewer.open_view("demo", 1)  # two reviewers on the same pair
    with ViewerTab(viewer, a.path) as ta, ViewerTab(viewer, b.path) as tb:
        ta.tab.layer_boxes["target"].value = False  # as the browser would: the GUI callback runs
        assert a.display["layers"]["target"] is False and _node(ta, "/pair/target").visible is False
        assert b.display["layers"]["target"] is True and _node(tb, "/pair/target").visible is True
        assert tb.tab.layer_boxes["target"].value is True
        ta.tab.sliders["threshold"].value = 0.3
        assert a.sliders["threshold"] == 0.3 and b.sliders["threshold"] == 0.8
        assert tb.tab.sliders["threshold"].value == 0.8
        b.set_display(point_size=0.3)
        assert _node(tb, "/pair/source").point_size == pytest.approx(0.3)
        assert _node(ta, "/pair/source").point_size == pytest.approx(0.08)
        box = int(np.flatnonzero(scene.fit.kept)[0])
        focus = a.focus_box(box)
        assert focus["tabs"] == 1 and b.focus is None
        assert np.allclose(ta.tab.camera_target["look_at"], scene.fit.boxes[box, :3])
        # The client's camera (as the server holds it until the browser reports back) looks at the box.
        assert np.allclose(ta.client.camera.look_at, scene.fit.boxes[box, :3])
        assert np.allclose(ta.client.camera.position, focus["position"])
        assert tb.tab.camera_target is None  # the other reviewer's camera is left where it is


def test_a_duplicated_tab_follows_its_twin_and_a_reload_keeps_the_view(viewer):
    a = viewer.open_view("demo", 1)
    with ViewerTab(viewer, a.path) as t1, ViewerTab(viewer, a.path) as t2:
        assert len(a.tabs) == 2
        t1.tab.static_boxes.value = True
        assert t2.tab.static_boxes.value is True and a.display["static_boxes"] is True
        t2.tab.seed.value = 5
        assert t1.tab.seed.value == 5 and a.sliders["seed"] == 5
    # The page reloads with its token: the same view, its settings kept.
    again = viewer.open_view("demo", 1, token=a.token)
    assert again is a and again.display["static_boxes"] is True and again.sliders["seed"] == 5
    # A token kept from another pair does not carry that view over.
    other = viewer.open_view("demo", 2, token=a.token)
    assert other is not a and other.token != a.token and other.pair_id == 2


def test_a_tab_reconnecting_after_a_restart_gets_its_pair_back(viewer, scene):
    earlier = viewer.new_token("demo", 1)  # handed out before the restart: never opened here
    with ViewerTab(viewer, f"/view/demo/1/{earlier}") as t:
        view = viewer.view(earlier)
        assert view.pair_id == 1 and set(view.node_names()) == LAYER_NODES and t.tab.view is view
    missing = viewer.new_token("demo", 9)
    with ViewerTab(viewer, f"/view/demo/9/{missing}") as t:
        assert "Cannot show pair 9" in t.tab.pair_md.content and "no pair 9" in t.tab.pair_md.content
        assert viewer.view(missing).node_names() == []
    with ViewerTab(viewer, "/") as t:
        assert t.tab is None and viewer.info()["lobby_tabs"] == 1


def test_only_view_tokens_this_server_signed_open_a_view(viewer, scene):
    from app.web.viewer import Viewer as Other

    forged = "a" * 28
    for path in (f"/view/demo/1/{forged}", f"/view/demo/2/{viewer.new_token('demo', 1)}",
                 "/view/demo/1/tokenmadeupbyapage"):
        with ViewerTab(viewer, path, lobby=True) as t:
            assert t.tab is None  # nothing drawn: no pair reaches a tab without a token of the pair
    assert all(v["pair_id"] != 2 for v in viewer.info()["views"])
    assert not viewer.token_valid(forged, "demo", 1) and viewer.token_valid(viewer.new_token("demo", 1), "demo", 1)
    # A page's kept token survives a restart with the same secret, not one with another.
    same, other = Other(port=0, secret="s" * 20), Other(port=0, secret="t" * 20)
    kept = Other(port=0, secret="s" * 20).new_token("demo", 1)
    assert same.token_valid(kept, "demo", 1) and not other.token_valid(kept, "demo", 1)
    assert not same.token_valid(kept, "demo", 2) and not same.token_valid(kept, "other", 1)
    page_token = viewer.open_view("demo", 1, token="pagechosen-token-0001")
    assert page_token.token != "pagechosen-token-0001"  # a token the server did not sign is replaced
    from app.errors import ViewNotFound

    with pytest.raises(ViewNotFound):
        viewer.view("neveropened")


def test_views_beyond_the_limit_are_dropped_idle_first(scene):
    v = Viewer(port=0, preview_points=512, max_views=3)
    v.loader = lambda project, pair_id: scene
    v.start()
    try:
        first = v.open_view("demo", 1)
        with ViewerTab(v, first.path):
            views = [v.open_view("demo", 1) for _ in range(4)]
            tokens = {x["view"] for x in v.info()["views"]}
            assert first.token in tokens and len(tokens) == 3  # the view with a tab is kept
            assert views[-1].token in tokens and views[0].token not in tokens
    finally:
        v.stop()


def test_display_controls_change_the_nodes(viewer, scene):
    view = viewer.open_view("demo", 1)
    with ViewerTab(viewer, view.path) as t:
        # A readable default: the target, the warped source, the moving boxes and their flow.
        assert view.display["layers"] == {"source": False, "target": True, "warped": True, "boxes": True,
                                          "flow": True, "preview": False, "network": True}
        assert _node(t, "/pair/source").visible is False and _node(t, "/pair/preview").visible is False
        view.set_display(point_size=0.25, layers={"flow": False, "target": False, "source": True})
        assert _node(t, "/pair/source").point_size == pytest.approx(0.25)
        assert _node(t, "/pair/preview").point_size == pytest.approx(0.25)
        assert _node(t, "/pair/flow").visible is False and _node(t, "/pair/target").visible is False
        assert _node(t, "/pair/source").visible is True and t.tab.layer_boxes["source"].value is True
        view.set_display(colour_mode="EPE")
        assert t.tab.colour_mode.value == "EPE"
        finite = np.isfinite(scene.pc1).all(axis=1)
        assert np.array_equal(_node(t, "/pair/source").colors, colour_scale(scene.epe[finite], EPE_STOPS))
        view.set_display(colour_mode="dynamic")
        colours = _node(t, "/pair/source").colors
        moving = scene.fit.dynamic[finite]
        assert (colours[moving] == LAYER_COLOURS["moving"]).all() and (colours[~moving] == LAYER_COLOURS["source"]).all()
        # Motion colours: static rows grey, moving ones on the speed scale; residual colours: the
        # warped rows' distance to the target, naive nearest neighbour as the oracle.
        view.set_display(colour_mode="motion")
        colours = _node(t, "/pair/source").colors
        speed = scene.motion_speed[finite]
        assert (colours[speed < 0.05] == LAYER_COLOURS["unscored"]).all()
        assert np.array_equal(colours[speed >= 0.05], colour_scale(speed[speed >= 0.05], MOTION_STOPS))
        assert (speed >= 0.05).sum() > 50 and "motion beyond the ego motion" in t.tab.legend.content
        view.set_display(colour_mode="residual")
        warped = (scene.pc1 + scene.fit.flow)[finite][::97].astype(np.float64)
        tgt = scene.pc2[np.isfinite(scene.pc2).all(axis=1)].astype(np.float64)
        naive = np.minimum(np.sqrt(((warped[:, None, :] - tgt[None, :, :]) ** 2).sum(-1)).min(1), 1.0)
        np.testing.assert_allclose(scene.residual[finite][::97], naive, atol=1e-5)
        assert np.array_equal(_node(t, "/pair/source").colors, colour_scale(scene.residual[finite], EPE_STOPS))
        with pytest.raises(ValueError, match="unknown layer"):
            view.set_display(layers={"mesh": True})
        # Showing the pair again (a new fit) keeps the display settings.
        view.show(scene)
        assert _node(t, "/pair/flow").visible is False and _node(t, "/pair/source").point_size == pytest.approx(0.25)
    # The pair without ground truth or fit refuses the colourings it cannot show.
    bare = viewer.open_view("demo", 2)
    with pytest.raises(ValueError, match="ground truth and a fit"):
        bare.set_display(colour_mode="EPE")
    with pytest.raises(ValueError, match="labelled pair"):
        bare.set_display(colour_mode="motion")


def test_threshold_slider_switches_boxes_between_dynamic_and_static(viewer, scene):
    view = viewer.open_view("demo", 1)
    with ViewerTab(viewer, view.path) as t:
        K = len(scene.fit.boxes)
        dynamic = int((scene.fit.motion_prob >= 0.8).sum())
        assert 0 < dynamic < K  # static boxes hidden by default
        assert _node(t, "/pair/boxes").points.shape[0] == 13 * dynamic
        view.set_display(static_boxes=True)
        t.tab.sliders["threshold"].value = 1.0  # as the browser would: the GUI callback runs
        assert _node(t, "/pair/boxes").points.shape[0] == 24 * K
        t.tab.sliders["threshold"].value = 0.0
        assert _node(t, "/pair/boxes").points.shape[0] == 13 * K
        assert "J = 0.00" in t.tab.legend.content


def test_slider_change_regenerates_the_preview_debounced(viewer, scene):
    view = viewer.open_view("demo", 1)
    with ViewerTab(viewer, view.path) as t:
        view.preview({"prob_noise": 0.0, "box_trans_m": 0.0, "box_rot_deg": 0.0, "threshold": 0.5})
        assert t.tab.sliders["threshold"].value == 0.5  # the GUI follows the API
        before = _node(t, "/pair/preview").points.copy()
        stamp = view.last_preview["drawn_at"]
        t0 = time.perf_counter()
        for v in (0.5, 1.0, 1.5, 2.0):  # a drag: several updates, one recomputation at the end
            t.tab.sliders["box_trans_m"].value = v
        _wait(lambda: view.last_preview["drawn_at"] != stamp)
        latency = time.perf_counter() - t0
        after = _node(t, "/pair/preview").points
        assert latency < 0.2, f"slider to scene took {latency * 1000:.0f} ms"
        assert view.last_preview["values"]["box_trans_m"] == 2.0
        assert after.shape == before.shape and not np.allclose(after, before)
        assert np.abs(after - before).max() > 0.05  # the moving boxes' rows moved by the noise
        with pytest.raises(ValueError, match="prob_noise"):
            view.preview({"prob_noise": 0.5})
        assert view.sliders["prob_noise"] == 0.0  # refused values leave the controls alone


def test_preview_matches_the_label_generator(viewer, scene):
    from sfl_core.augment import AugmentConfig, make_label

    view = viewer.open_view("demo", 1)
    with ViewerTab(viewer, view.path) as t:
        values = {"threshold": 0.6, "ego_rot_deg": 2.0, "ego_trans_m": 0.1, "box_rot_deg": 3.0, "box_trans_m": 0.4,
                  "prob_noise": 0.05, "variants": 10, "variant": 3, "seed": 7}
        stats = view.preview(values)
        cfg = AugmentConfig.from_sliders(threshold=0.6, ego_rot_deg=2.0, ego_trans_m=0.1, box_rot_deg=3.0,
                                         box_trans_m=0.4, prob_noise=0.05, variants=10)
        label = make_label(scene.pc1, scene.fit, cfg, seed=7, variant=3, rows=view.preview_rows)
        node = _node(t, "/pair/preview")
        assert np.array_equal(node.points, label.pc2[label.valid])
        assert (node.colors[label.dynamic[label.valid]] == LAYER_COLOURS["preview_dynamic"]).all()
        assert stats["n_dynamic_rows"] == int(label.dynamic.sum()) and stats["seconds"] < 0.2
        assert t.tab.sliders["variant"].value == 3 and t.tab.seed.value == 7


def _step(it: int, n: int = 500, x: float | None = None) -> dict:
    boxes = np.tile([[float(it if x is None else x), 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]], (3, 1))
    return {"iteration": it, "loss": 1.0 / (it + 1), "ego_T": np.eye(4), "boxes": boxes,
            "motion_prob": np.array([0.1, 0.5, 0.95]),
            "warped": np.random.default_rng(it).normal(size=(n, 3)).astype(np.float32)}


def test_live_stream_is_rate_limited_and_draws_the_latest_step(viewer, scene):
    view = viewer.open_view("demo", 1)
    with ViewerTab(viewer, view.path) as t:
        session = viewer.live_session("demo", 1, total_iterations=40)
        t0 = time.perf_counter()
        for it in range(40):  # 40 steps in about 1.2 s, faster than the 10 Hz stream
            session.push(_step(it))
            time.sleep(0.03)
        elapsed = time.perf_counter() - t0
        session.close("finished")
        assert 5 <= session.rate() <= 12 and len(session.draws) <= elapsed * 10 + 3
        assert _node(t, "/pair/warped").points.shape == (500, 3)
        assert np.allclose(_node(t, "/pair/boxes").points[:, :, 0].mean(), 39.0, atol=1.0)  # the last step
        x, y = t.tab.loss_plot.data
        assert len(x) == 40 and y[-1] == pytest.approx(1.0 / 40)
        assert t.tab.progress.value == 100.0 and t.tab.opt_md.content == "finished"
        assert view.info()["live"]["updates"] == len(session.draws)


def test_live_stream_reaches_only_the_views_of_its_pair(viewer, scene):
    mine, other = viewer.open_view("demo", 1), viewer.open_view("demo", 2)
    with ViewerTab(viewer, mine.path) as tm, ViewerTab(viewer, other.path) as to:
        session = viewer.live_session("demo", 1, total_iterations=10)
        session.push(_step(0, n=50))
        _wait(lambda: len(session.draws) == 1)
        assert _node(tm, "/pair/warped").points.shape == (50, 3)
        # A second view of the pair opened mid-stream joins it.
        late = viewer.open_view("demo", 1)
        with ViewerTab(viewer, late.path) as tl:
            session.push(_step(1, n=70))
            _wait(lambda: len(session.draws) == 2)
            session.close("done")
            assert _node(tl, "/pair/warped").points.shape == (70, 3) and tl.tab.opt_md.content == "done"
        assert _node(tm, "/pair/warped").points.shape == (70, 3)
        assert _node(to, "/pair/warped") is None and _node(to, "/pair/boxes") is None
        assert to.tab.opt_md.content != "done"


def test_live_optimisation_through_the_on_step_hook(viewer, sim):
    from dataclasses import replace

    from sfl_core.labeller.config import resolve_labeller_config
    from sfl_core.pipeline import estimate

    p = sim.pair
    view = viewer.open_view("demo", 1, scene=PairScene(project="demo", pair_id=1, name="live", pc1=p.pc1, pc2=p.pc2))
    with ViewerTab(viewer, view.path) as t:
        cfg = resolve_labeller_config("fast")
        cfg = replace(cfg, optimize=replace(cfg.optimize, iterations=12))
        session = viewer.live_session("demo", 1, total_iterations=12)
        fit = estimate(p, cfg, on_step=session.push, step_every=1)
        session.close()
        assert len(session.iterations) == 12 and session.draws
        assert _node(t, "/pair/boxes") is not None and _node(t, "/pair/warped").points.shape[1] == 3
        assert fit.loss_history.shape[0] >= 1


def test_load_pair_scene_from_a_project(tmp_path):
    root = make_project(tmp_path / "projects", "demo", n_pairs=2, labelled=1)
    from app.store import Store

    with Store.open(root) as store:
        labelled = load_pair_scene(store, 1)
        bare = load_pair_scene(store, 2)
    assert labelled.fit is not None and labelled.fit_id == 1 and labelled.gt_flow is not None
    assert labelled.epe.shape == (len(labelled.pc1),) and np.nanmax(labelled.epe) > 0
    assert bare.fit is None and bare.fit_id is None and bare.epe is None and bare.pc1.dtype == np.float32


def test_editing_from_a_tab_gui_fields_handles_and_buttons(viewer, scene):
    from sfl_core.labeller.flow import box_motion

    view = viewer.open_view("demo", 1)
    fit = scene.fit
    k = int(np.flatnonzero(fit.kept & (fit.box_points > 50))[0])
    b = fit.boxes[k]
    with ViewerTab(viewer, view.path) as t:
        # A click ray straight down through the box picks it.
        assert view.pick(b[:3] + np.array([0.0, 0.0, 30.0]), (0.0, 0.0, -1.0)) == k
        assert view.pick(b[:3] + np.array([0.0, 0.0, 30.0]), (0.0, 0.0, 1.0)) is None
        t.tab.box_number.value = k  # as the browser would
        assert view.selected == k and {"/edit/box", "/edit/ghost"} <= set(t.tab.handles)
        assert t.tab.size.value == pytest.approx(tuple(b[3:6]))
        # Typing a motion is one edit; the warped cloud moves at once.
        t.tab.motion.value = (0.7, 0.0)
        assert view.draft.summary()["n_ops"] == 1
        got = box_motion(view.scene.fit.ego_T, view.scene.fit.boxes[k], view.scene.fit.box_T[k])
        assert got[1] == pytest.approx(0.7) and got[2] == pytest.approx(0.0)
        # Dragging the ghost to the box's true place in the target sets the true motion.
        true = box_motion(fit.ego_T, b, fit.box_T[k])
        c2 = (fit.box_T[k] @ np.append(b[:3], 1.0))[:3]
        ghost = t.tab.handles["/edit/ghost"]
        ghost.position = tuple(c2)
        ghost.wxyz = (np.cos((b[6] + true[0] + np.arctan2(fit.ego_T[1, 0], fit.ego_T[0, 0])) / 2), 0.0, 0.0,
                      np.sin((b[6] + true[0] + np.arctan2(fit.ego_T[1, 0], fit.ego_T[0, 0])) / 2))
        t.tab._dragged("/edit/ghost")  # the end of the drag
        now = view.scene.fit
        np.testing.assert_allclose(box_motion(now.ego_T, now.boxes[k], now.box_T[k]), true, atol=1e-6)
        mine = now.point_box == k
        assert np.linalg.norm(now.flow[mine] - scene.gt_flow[mine], axis=1).mean() < 0.02  # the truth, noise-free
        # Dragging the box itself moves it; its fields follow.
        handle = t.tab.handles["/edit/box"]
        handle.position = (float(b[0]) + 0.5, float(b[1]), float(b[2]))
        t.tab._dragged("/edit/box")
        assert view.scene.fit.boxes[k, 0] == pytest.approx(b[0] + 0.5) and t.tab.centre.value[0] == pytest.approx(b[0] + 0.5)
        n = view.draft.summary()["n_ops"]
        t.tab.undo_button.value = True  # a click
        assert view.draft.summary()["n_ops"] == n - 1 and view.scene.fit.boxes[k, 0] == pytest.approx(b[0])
        t.tab.redo_button.value = True
        assert view.draft.summary()["n_ops"] == n
        t.tab.refit_button.value = True  # the movers pass around the box, the edited box held
        assert view.draft.ops[-1] == {"op": "refit_around", "box": k, "radius": 8.0}
        assert view.scene.fit.boxes[k, 0] == pytest.approx(b[0] + 0.5)
        # A new box from the template, placed where a click meets the ground; then static; then discarded.
        t.tab.template.value = "car"
        t.tab._add_box((float(b[0]) + 15.0, float(b[1])))
        assert view.selected == len(fit.boxes) and view.scene.fit.boxes[-1, 3:6].tolist() == [4.6, 1.9, 1.6]
        t.tab.static_button.value = True
        assert not view.scene.fit.kept[-1]
        t.tab.delete_button.value = True
        assert view.scene.fit.motion_prob[-1] == 0.0
        t.tab.discard_button.value = True
        assert view.draft is None and len(view.scene.fit.boxes) == len(fit.boxes)
        assert np.array_equal(view.scene.fit.flow, fit.flow, equal_nan=True)
        t.tab.fit_button.value = True  # no box selected any more: the tab says so
        assert "Select a box first" in t.tab.edit_md.content
