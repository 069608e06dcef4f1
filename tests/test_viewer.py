"""The 3D viewer on the server side: scene nodes created, updated and removed (read back through
viser's scene API), the slider preview, the live optimisation stream. No browser."""

from __future__ import annotations

import time

import numpy as np
import pytest
from web_helpers import make_project, oracle_fit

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


@pytest.fixture
def viewer():
    v = Viewer(port=0, preview_points=2048, flow_vectors=300, live_rate_hz=10.0)
    v.start()
    yield v
    v.stop()


def _node(viewer: Viewer, name: str):
    return viewer.server.scene.get_handle_by_name(name)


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


def test_port_zero_is_read_back_and_nodes_follow_the_pair(viewer, scene, sim):
    assert viewer.port > 0 and viewer.url == f"http://127.0.0.1:{viewer.port}/"
    drawn = viewer.show_pair(scene)
    assert set(drawn["nodes"]) == LAYER_NODES and drawn["preview"]["n_points"] == 2048
    for name in LAYER_NODES:
        assert _node(viewer, name) is not None, name
    src = _node(viewer, "/pair/source")
    finite = np.isfinite(scene.pc1).all(axis=1)
    assert src.precision == "float32" and src.points.dtype == np.float32 and len(src.points) == finite.sum()
    assert np.array_equal(src.points, scene.pc1[finite])  # float32 kept exactly
    assert (src.colors == LAYER_COLOURS["source"]).all()
    warped = _node(viewer, "/pair/warped")
    want = (scene.pc1 + scene.fit.flow)[finite & np.isfinite(scene.fit.flow).all(axis=1)]
    assert np.allclose(warped.points, want)
    boxes = _node(viewer, "/pair/boxes")
    dyn = scene.fit.motion_prob >= 0.8
    assert boxes.points.shape == (13 * dyn.sum(), 2, 3)  # every dynamic box in one node (static ones hidden)

    # A pair without a fit: its layers replace the old ones, which are gone from the scene.
    bare = PairScene(project="demo", pair_id=2, name="bare", pc1=scene.pc2, pc2=scene.pc1)
    drawn = viewer.show_pair(bare)
    assert set(drawn["nodes"]) == {"/pair/source", "/pair/target"} and drawn["preview"] is None
    for name in LAYER_NODES - {"/pair/source", "/pair/target"}:
        assert _node(viewer, name) is None, name
    assert len(_node(viewer, "/pair/source").points) == np.isfinite(scene.pc2).all(axis=1).sum()
    assert viewer.shows("demo", 2) and not viewer.shows("demo", 1)
    viewer.clear()
    assert viewer.node_names() == [] and all(_node(viewer, n) is None for n in LAYER_NODES)


def test_display_controls_change_the_nodes(viewer, scene):
    viewer.show_pair(scene)
    # A readable default: the target, the warped source, the moving boxes and their flow.
    assert viewer.display()["layers"] == {"source": False, "target": True, "warped": True, "boxes": True,
                                          "flow": True, "preview": False}
    assert _node(viewer, "/pair/source").visible is False and _node(viewer, "/pair/preview").visible is False
    viewer.set_display(point_size=0.25, layers={"flow": False, "target": False, "source": True})
    assert _node(viewer, "/pair/source").point_size == pytest.approx(0.25)
    assert _node(viewer, "/pair/preview").point_size == pytest.approx(0.25)
    assert _node(viewer, "/pair/flow").visible is False and _node(viewer, "/pair/target").visible is False
    assert _node(viewer, "/pair/source").visible is True
    viewer.set_display(colour_mode="EPE")
    finite = np.isfinite(scene.pc1).all(axis=1)
    assert np.array_equal(_node(viewer, "/pair/source").colors, colour_scale(scene.epe[finite], EPE_STOPS))
    viewer.set_display(colour_mode="dynamic")
    colours = _node(viewer, "/pair/source").colors
    moving = scene.fit.dynamic[finite]
    assert (colours[moving] == LAYER_COLOURS["moving"]).all() and (colours[~moving] == LAYER_COLOURS["source"]).all()
    # Motion colours: static rows grey, moving ones on the speed scale; residual colours: the
    # warped rows' distance to the target, naive nearest neighbour as the oracle.
    viewer.set_display(colour_mode="motion")
    colours = _node(viewer, "/pair/source").colors
    speed = scene.motion_speed[finite]
    assert (colours[speed < 0.05] == LAYER_COLOURS["unscored"]).all()
    assert np.array_equal(colours[speed >= 0.05], colour_scale(speed[speed >= 0.05], MOTION_STOPS))
    assert (speed >= 0.05).sum() > 50 and "motion beyond the ego motion" in viewer.legend.content
    viewer.set_display(colour_mode="residual")
    warped = (scene.pc1 + scene.fit.flow)[finite][::97].astype(np.float64)
    tgt = scene.pc2[np.isfinite(scene.pc2).all(axis=1)].astype(np.float64)
    naive = np.minimum(np.sqrt(((warped[:, None, :] - tgt[None, :, :]) ** 2).sum(-1)).min(1), 1.0)
    np.testing.assert_allclose(scene.residual[finite][::97], naive, atol=1e-5)
    assert np.array_equal(_node(viewer, "/pair/source").colors, colour_scale(scene.residual[finite], EPE_STOPS))
    with pytest.raises(ValueError, match="unknown layer"):
        viewer.set_display(layers={"mesh": True})
    # A new pair keeps the display settings.
    viewer.show_pair(scene)
    assert _node(viewer, "/pair/flow").visible is False and _node(viewer, "/pair/source").point_size == pytest.approx(0.25)


def test_threshold_slider_switches_boxes_between_dynamic_and_static(viewer, scene):
    viewer.show_pair(scene)
    K = len(scene.fit.boxes)
    dynamic = int((scene.fit.motion_prob >= 0.8).sum())
    assert 0 < dynamic < K  # static boxes hidden by default
    assert _node(viewer, "/pair/boxes").points.shape[0] == 13 * dynamic
    viewer.set_display(static_boxes=True)
    viewer.sliders["threshold"].value = 1.0  # as the browser would: the GUI callback runs
    assert _node(viewer, "/pair/boxes").points.shape[0] == 24 * K
    viewer.sliders["threshold"].value = 0.0
    assert _node(viewer, "/pair/boxes").points.shape[0] == 13 * K
    assert "J = 0.00" in viewer.legend.content


def test_slider_change_regenerates_the_preview_debounced(viewer, scene):
    viewer.show_pair(scene)
    viewer.preview({"prob_noise": 0.0, "box_trans_m": 0.0, "box_rot_deg": 0.0, "threshold": 0.5})
    before = _node(viewer, "/pair/preview").points.copy()
    stamp = viewer.last_preview["drawn_at"]
    t0 = time.perf_counter()
    for v in (0.5, 1.0, 1.5, 2.0):  # a drag: several updates, one recomputation at the end
        viewer.sliders["box_trans_m"].value = v
    _wait(lambda: viewer.last_preview["drawn_at"] != stamp)
    latency = time.perf_counter() - t0
    after = _node(viewer, "/pair/preview").points
    assert latency < 0.2, f"slider to scene took {latency * 1000:.0f} ms"
    assert viewer.last_preview["values"]["box_trans_m"] == 2.0
    assert after.shape == before.shape and not np.allclose(after, before)
    assert np.abs(after - before).max() > 0.05  # the moving boxes' rows moved by the noise
    with pytest.raises(ValueError, match="prob_noise"):
        viewer.preview({"prob_noise": 0.5})
    assert viewer.slider_values()["prob_noise"] == 0.0  # refused values leave the controls alone


def test_preview_matches_the_label_generator(viewer, scene):
    from sfl_core.augment import AugmentConfig, make_label

    viewer.show_pair(scene)
    values = {"threshold": 0.6, "ego_rot_deg": 2.0, "ego_trans_m": 0.1, "box_rot_deg": 3.0, "box_trans_m": 0.4,
              "prob_noise": 0.05, "variants": 10, "variant": 3, "seed": 7}
    stats = viewer.preview(values)
    cfg = AugmentConfig.from_sliders(threshold=0.6, ego_rot_deg=2.0, ego_trans_m=0.1, box_rot_deg=3.0,
                                     box_trans_m=0.4, prob_noise=0.05, variants=10)
    label = make_label(scene.pc1, scene.fit, cfg, seed=7, variant=3, rows=viewer.preview_rows)
    node = _node(viewer, "/pair/preview")
    assert np.array_equal(node.points, label.pc2[label.valid])
    assert (node.colors[label.dynamic[label.valid]] == LAYER_COLOURS["preview_dynamic"]).all()
    assert stats["n_dynamic_rows"] == int(label.dynamic.sum()) and stats["seconds"] < 0.2


def test_live_stream_is_rate_limited_and_draws_the_latest_step(viewer, scene):
    viewer.show_pair(scene)
    session = viewer.live_session(total_iterations=40)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for it in range(40):  # 40 steps in about 1.2 s, faster than the 10 Hz stream
        boxes = np.tile([[float(it), 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]], (3, 1))
        session.push({"iteration": it, "loss": 1.0 / (it + 1), "ego_T": np.eye(4), "boxes": boxes,
                      "motion_prob": np.array([0.1, 0.5, 0.95]), "warped": rng.normal(size=(500, 3)).astype(np.float32)})
        time.sleep(0.03)
    elapsed = time.perf_counter() - t0
    session.close("finished")
    assert 5 <= session.rate() <= 12 and len(session.draws) <= elapsed * 10 + 3
    assert _node(viewer, "/pair/warped").points.shape == (500, 3)
    assert np.allclose(_node(viewer, "/pair/boxes").points[:, :, 0].mean(), 39.0, atol=1.0)  # the last step
    x, y = viewer.loss_plot.data
    assert len(x) == 40 and y[-1] == pytest.approx(1.0 / 40)
    assert viewer.progress.value == 100.0 and viewer.opt_md.content == "finished"


def test_live_stream_stops_drawing_when_another_pair_is_opened(viewer, scene):
    viewer.show_pair(scene)
    session = viewer.live_session(total_iterations=10)
    step = {"iteration": 0, "loss": 1.0, "ego_T": np.eye(4), "boxes": np.array([[0.0, 0, 0, 4, 2, 1.5, 0]]),
            "motion_prob": np.array([0.9]), "warped": np.zeros((50, 3), np.float32)}
    session.push(step)
    _wait(lambda: len(session.draws) == 1)
    assert _node(viewer, "/pair/warped").points.shape == (50, 3)
    other = PairScene(project="demo", pair_id=2, name="other", pc1=scene.pc2, pc2=scene.pc1)
    viewer.show_pair(other)
    session.push(dict(step, iteration=1, warped=np.ones((70, 3), np.float32)))
    time.sleep(0.3)
    session.close("done")
    assert _node(viewer, "/pair/warped") is None and _node(viewer, "/pair/boxes") is None
    assert viewer.opt_md.content != "done"


def test_live_optimisation_through_the_on_step_hook(viewer, sim):
    from dataclasses import replace

    from sfl_core.labeller.config import resolve_labeller_config
    from sfl_core.pipeline import estimate

    p = sim.pair
    viewer.show_pair(PairScene(project="demo", pair_id=1, name="live", pc1=p.pc1, pc2=p.pc2))
    cfg = resolve_labeller_config("fast")
    cfg = replace(cfg, optimize=replace(cfg.optimize, iterations=12))
    session = viewer.live_session(total_iterations=12)
    fit = estimate(p, cfg, on_step=session.push, step_every=1)
    session.close()
    assert len(session.iterations) == 12 and session.draws
    assert _node(viewer, "/pair/boxes") is not None and _node(viewer, "/pair/warped").points.shape[1] == 3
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
