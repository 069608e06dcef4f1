"""The JSON API through TestClient: every route, the one error shape, bad input, jobs."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from web_helpers import TEST_TOKEN, ViewerTab, api_client, make_project

from app.store import Store
from app.web.main import create_app
from app.web.settings import Settings


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A projects folder with project ``demo``: 3 tiny pairs, pairs 1 and 2 with oracle fits."""
    projects = tmp_path_factory.mktemp("tpl") / "projects"
    make_project(projects, "demo", n_pairs=3, labelled=2)
    return projects


@pytest.fixture
def projects(template, tmp_path) -> Path:
    """A fresh copy of the template projects folder for one test."""
    out = tmp_path / "projects"
    shutil.copytree(template, out)
    return out


def _app(projects: Path, **kw):
    return create_app(Settings(projects_dir=projects, viser_port=0, label_engine="inline", label_workers=1,
                               token=TEST_TOKEN, **kw))


@pytest.fixture
def client(projects):
    with api_client(_app(projects)) as c:
        yield c


def _error(res, status: int) -> str:
    assert res.status_code == status, res.text
    body = res.json()
    assert body["ok"] is False and body["status"] == status and isinstance(body["error"], str) and body["error"]
    assert set(body) == {"ok", "error", "status"}
    return body["error"]


def _wait_job(client, job_id: int, project: str = "demo", timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/api/projects/{project}/jobs/{job_id}").json()
        if job["state"] != "running":
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still running after {timeout} s")


def test_every_api_route_has_a_docstring_and_is_in_the_openapi_schema(client):
    schema = client.get("/openapi.json").json()
    documented = {(path, method.upper()) for path, ops in schema["paths"].items() for method in ops}
    from app.web.routes import ROUTERS

    routes = [r for router in ROUTERS for r in router.routes] + list(client.app.routes)
    api_routes = [r for r in routes if getattr(r, "path", "").startswith("/api")]
    assert len(api_routes) == 44  # 38 + runs, plot, metrics, evaluations, one evaluation, a view's network
    for route in api_routes:
        assert route.endpoint.__doc__, f"{route.path} has no docstring"
        for method in route.methods - {"HEAD"}:
            assert (route.path, method) in documented, (route.path, method)
    assert client.get("/docs").status_code == 200


def test_health_projects_and_summary(client):
    health = client.get("/api/health").json()
    assert health["ok"] and health["viewer_port"] > 0
    listed = client.get("/api/projects").json()["projects"]
    assert [p["name"] for p in listed] == ["demo"]
    assert listed[0]["counts"]["labelled"] == 2 and listed[0]["counts"]["new"] == 1 and listed[0]["pairs"] == 3
    s = client.get("/api/projects/demo").json()
    assert s["pairs"] == 3 and s["with_gt"] == 3 and s["counts"]["labelled"] == 2
    assert s["viewer"]["port"] == health["viewer_port"] and s["jobs_running"] == []
    worst = max(client.get("/api/projects/demo/pairs").json()["items"][:2], key=lambda r: r["quality"])
    assert s["next_review"] == worst["id"]


def test_pairs_paging_sorting_and_filters(client):
    base = "/api/projects/demo/pairs"
    page = client.get(base, params={"sort": "quality", "desc": True}).json()
    q = [r["quality"] for r in page["items"]]
    assert page["total"] == 3 and q[2] is None and q[0] > q[1]  # worst first, unscored last
    assert client.get(base, params={"sort": "quality"}).json()["items"][0]["quality"] == q[1]
    first = client.get(base, params={"limit": 2, "offset": 0}).json()
    second = client.get(base, params={"limit": 2, "offset": 2}).json()
    assert [r["id"] for r in first["items"]] == [1, 2] and [r["id"] for r in second["items"]] == [3]
    assert first["total"] == second["total"] == 3
    assert [r["id"] for r in client.get(base, params={"status": "new"}).json()["items"]] == [3]
    both = client.get(base, params=[("status", "new"), ("status", "labelled")]).json()
    assert both["total"] == 3
    epe = sorted(r["epe3d"] for r in page["items"] if r["epe3d"] is not None)
    cut = client.get(base, params={"epe_max": (epe[0] + epe[1]) / 2}).json()
    assert [r["epe3d"] for r in cut["items"]] == [epe[0]]
    assert client.get(base, params={"has_gt": False}).json()["total"] == 0
    assert client.get(base, params={"quality_max": 1e-6}).json()["total"] == 0
    assert [r["name"] for r in client.get(base, params={"q": "001"}).json()["items"]] == ["pair_001"]
    assert client.get(base, params={"q": "%"}).json()["total"] == 0  # LIKE wildcards are literal
    by_epe = client.get(base, params={"sort": "epe", "desc": True}).json()["items"]
    assert by_epe[0]["epe3d"] == epe[-1]
    # The challenge metric of each labelled pair (the tiny scenes carry classes and ego motion).
    mdyn = [r["mdyn"] for r in client.get(base, params={"sort": "mdyn"}).json()["items"]]
    assert all(m is not None and m >= 0 for m in mdyn[:2]) and mdyn[0] <= mdyn[1] and mdyn[2] is None


def test_one_pair_and_its_fits(client):
    pair = client.get("/api/projects/demo/pairs/1").json()
    assert pair["id"] == 1 and pair["fit"]["state"] == "ok" and len(pair["frames"]) == 2 and pair["review"] is None
    assert pair["fit"]["metrics"]["epe3d"] == pytest.approx(pair["epe3d"])
    fits = client.get("/api/projects/demo/pairs/1/fits").json()["fits"]
    assert [f["id"] for f in fits] == [pair["fit_id"]]
    fit = client.get(f"/api/projects/demo/pairs/1/fits/{fits[0]['id']}").json()
    assert len(fit["summary"]["boxes"]) == fit["n_boxes"] and np.array(fit["summary"]["ego_T"]).shape == (4, 4)
    assert client.get(f"/api/projects/demo/pairs/1/fits/{fits[0]['id']}", params={"arrays": False}).json()["summary"] is None
    _error(client.get(f"/api/projects/demo/pairs/2/fits/{fits[0]['id']}"), 404)  # another pair's fit
    assert client.get("/api/projects/demo/pairs/3/fits").json()["fits"] == []


@pytest.mark.parametrize("url, status", [
    ("/api/projects/nope", 404),
    ("/api/projects/nope/pairs", 404),
    ("/api/projects/.hidden/pairs", 422),
    ("/api/projects/..%2F..%2Fetc/pairs", 404),
    ("/api/projects/%2E%2E/pairs", 422),
    ("/api/projects/demo%2F..%2Fdemo/pairs", 404),
    ("/api/projects/demo/pairs/99", 404),
    ("/api/projects/demo/pairs/abc", 422),
    ("/api/projects/demo/pairs/0", 422),
    ("/api/projects/demo/pairs?sort=bogus", 422),
    ("/api/projects/demo/pairs?limit=0", 422),
    ("/api/projects/demo/pairs?limit=100000", 422),
    ("/api/projects/demo/pairs?status=bogus", 422),
    ("/api/projects/demo/pairs?quality_max=nan", 422),
    ("/api/projects/demo/pairs/1/fits/999", 404),
    ("/api/projects/demo/jobs/999", 404),
    ("/api/projects/demo/exports/999", 404),
    ("/api/projects/demo/label-sets/999", 404),
    ("/api/projects/demo/pairs/99/reviews", 404),
    ("/api/nothing-here", 404),
])
def test_bad_reads_get_one_error_shape(client, url, status):
    _error(client.get(url), status)


def test_bad_writes_get_clear_messages(client):
    assert "method DELETE" in _error(client.delete("/api/projects/demo/pairs/1"), 405)
    assert "decision" in _error(client.post("/api/projects/demo/pairs/1/reviews",
                                            json={"decision": "maybe", "reviewer": "ann"}), 422)
    assert "reviewer" in _error(client.post("/api/projects/demo/pairs/1/reviews", json={"decision": "accept"}), 422)
    assert "reviewer" in _error(client.post("/api/projects/demo/pairs/1/reviews",
                                            json={"decision": "accept", "reviewer": "   "}), 422)
    _error(client.post("/api/projects/demo/pairs/1/reviews", content=b"{not json",
                       headers={"Content-Type": "application/json"}), 422)
    assert "no fit" in _error(client.post("/api/projects/demo/pairs/3/reviews",
                                          json={"decision": "accept", "reviewer": "ann"}), 409)
    _error(client.post("/api/projects/demo/jobs/label", json={"preset": "nope"}), 422)
    _error(client.post("/api/projects/demo/pairs/1/fits", json={"iterations": 0}), 422)
    _error(client.post("/api/projects/demo/jobs/label", json={"pair_ids": [99]}), 404)


@pytest.mark.parametrize("field, value", [
    ("threshold", 1.5), ("threshold", -0.1), ("ego_rot_deg", 10.5), ("ego_trans_m", 1.01), ("box_rot_deg", 16),
    ("box_trans_m", 2.5), ("prob_noise", 0.31), ("variants", 0), ("variants", 101), ("seed", -1), ("seed", 1.5),
    ("variant", 100), ("unknown_slider", 1),
])
def test_out_of_range_sliders_are_refused_naming_the_slider(client, field, value):
    for url in ("/api/projects/demo/pairs/1/label-sets/preview", "/api/projects/demo/pairs/1/label-sets"):
        assert field in _error(client.post(url, json={field: value}), 422)


def _open(client, pair_id: int, token: str | None = None) -> dict:
    res = client.post(f"/api/projects/demo/pairs/{pair_id}/view", json={"view": token})
    assert res.status_code == 200, res.text
    return res.json()


def test_preview_and_label_sets(client):
    base = "/api/projects/demo/pairs/1/label-sets"
    calm = client.post(f"{base}/preview", json={"prob_noise": 0.0, "threshold": 0.5}).json()
    assert calm["n_points"] == 8192 and calm["values"]["threshold"] == 0.5  # no view: computed, not drawn
    view = _open(client, 1)
    with ViewerTab(client.app.state.web.viewer, view["path"]):
        drawn = client.post(f"{base}/preview", json={"prob_noise": 0.0, "threshold": 0.5, "view": view["view"]}).json()
        assert drawn["n_points"] == 8192
        shown = client.get(f"/api/viewer/views/{view['view']}").json()
        assert shown["pair"]["pair_id"] == 1 and "/pair/preview" in shown["nodes"]
        assert shown["sliders"]["threshold"] == 0.5 and shown["sliders"]["prob_noise"] == 0.0
    assert "shows pair 1" in _error(client.post("/api/projects/demo/pairs/2/label-sets/preview",
                                                json={"view": view["view"]}), 409)
    _error(client.post(f"{base}/preview", json={"view": "notaview00"}), 404)
    # With J above every P*_M no box is dynamic; at J = 0 every box holding points is.
    none = client.post(f"{base}/preview", json={"threshold": 1.0, "prob_noise": 0.0}).json()
    every = client.post(f"{base}/preview", json={"threshold": 0.0}).json()
    assert none["n_dynamic_rows"] == 0 and every["n_dynamic_rows"] > 0
    made = client.post(base, json={"seed": 3, "variants": 7, "prob_noise": 0.2})
    assert made.status_code == 201
    row = made.json()
    assert row["seed"] == 3 and row["variants"] == 7 and row["config"]["prob_noise"] == 0.2 and row["augment"] == "sliders"
    assert client.post(base, json={"seed": 3, "variants": 7, "prob_noise": 0.2}).json()["id"] == row["id"]
    assert client.get(f"/api/projects/demo/label-sets/{row['id']}").json()["config"] == row["config"]
    assert "not below variants" in _error(client.post(f"{base}/preview", json={"variants": 5, "variant": 5}), 422)
    assert "no fit" in _error(client.post("/api/projects/demo/pairs/3/label-sets", json={}), 409)
    assert "labelled pair" in _error(client.post("/api/projects/demo/pairs/3/label-sets/preview", json={}), 422)


def test_each_page_gets_its_own_view_and_display(client):
    a, b = _open(client, 2), _open(client, 1)
    assert a["view"] != b["view"] and a["path"] == f"/view/demo/2/{a['view']}"
    assert a["info"]["pair"]["pair_id"] == 2 and a["info"]["pair"]["has_gt"] is True
    listed = client.get("/api/viewer").json()
    assert {(v["view"], v["pair_id"]) for v in listed["views"]} >= {(a["view"], 2), (b["view"], 1)}
    with ViewerTab(client.app.state.web.viewer, a["path"]):
        nodes = client.get(f"/api/viewer/views/{a['view']}").json()["nodes"]
        assert {"/pair/source", "/pair/target", "/pair/warped", "/pair/boxes", "/pair/flow", "/pair/preview"} <= set(nodes)
    url = f"/api/viewer/views/{a['view']}/display"
    shown = client.put(url, json={"point_size": 0.2, "colour_mode": "EPE", "layers": {"flow": False}}).json()
    assert shown["point_size"] == 0.2 and shown["colour_mode"] == "EPE" and shown["layers"]["flow"] is False
    assert shown["layers"]["source"] is False and shown["layers"]["warped"] is True  # the readable default
    assert shown["static_boxes"] is False
    other = client.get(f"/api/viewer/views/{b['view']}").json()["display"]
    assert other["point_size"] == 0.08 and other["layers"]["flow"] is True  # the other page's view is untouched
    assert client.put(url, json={"static_boxes": True}).json()["static_boxes"] is True
    _error(client.put(url, json={"point_size": 5}), 422)
    _error(client.put(url, json={"layers": {"nope": True}}), 422)
    _error(client.put(url, json={"colour_mode": "rainbow"}), 422)
    for mode in ("motion", "residual"):
        assert client.put(url, json={"colour_mode": mode}).json()["colour_mode"] == mode
    # A reload sends its token back: the same view with its display; a token of another pair is not reused.
    again = _open(client, 2, a["view"])
    assert again["view"] == a["view"] and again["info"]["display"]["colour_mode"] == "residual"
    assert _open(client, 3, a["view"])["view"] != a["view"]
    unlabelled = _open(client, 3)
    assert unlabelled["info"]["display"]["colour_mode"] == "layer"
    bare = f"/api/viewer/views/{unlabelled['view']}/display"
    assert "ground truth and a fit" in _error(client.put(bare, json={"colour_mode": "EPE"}), 422)
    assert "labelled pair" in _error(client.put(bare, json={"colour_mode": "motion"}), 422)
    assert "3D view" in _error(client.get("/api/viewer/views/unknownview"), 404)
    _error(client.get("/api/viewer/views/bad!"), 422)
    _error(client.post("/api/projects/demo/pairs/2/view", json={"view": "x"}), 422)
    _error(client.post("/api/projects/demo/pairs/99/view"), 404)


def test_reviews_save_at_once_and_the_queue_is_worst_first(client, projects):
    items = client.get("/api/projects/demo/pairs", params={"sort": "quality", "desc": True}).json()["items"]
    worst, better = items[0]["id"], items[1]["id"]
    assert client.get("/api/projects/demo/pairs/next").json()["pair"]["id"] == worst
    assert client.get("/api/projects/demo/pairs/next", params={"after": worst}).json()["pair"]["id"] == better
    res = client.post(f"/api/projects/demo/pairs/{worst}/reviews", json={"decision": "accept", "reviewer": "ann", "note": "ok"})
    assert res.status_code == 201
    body = res.json()
    assert body["pair"]["status"] == "accepted" and body["review"]["reviewer"] == "ann" and body["next"]["id"] == better
    with Store.open(projects / "demo") as store:  # saved in the store, not just answered
        assert store.pairs.get(worst)["status"] == "accepted"
    client.post(f"/api/projects/demo/pairs/{worst}/reviews", json={"decision": "reject", "reviewer": "bob"})
    history = client.get(f"/api/projects/demo/pairs/{worst}/reviews").json()["reviews"]
    assert [r["decision"] for r in history] == ["reject", "accept"]
    assert client.get(f"/api/projects/demo/pairs/{worst}").json()["status"] == "rejected"
    assert client.get("/api/projects/demo/pairs/next").json()["pair"]["id"] == better
    bulk = client.post("/api/projects/demo/reviews", json={"pair_ids": [1, 2], "decision": "accept", "reviewer": "cy"})
    assert bulk.status_code == 201 and len(bulk.json()["reviews"]) == 2
    assert client.get("/api/projects/demo/pairs/next").json()["pair"] is None
    assert len(client.get("/api/projects/demo/reviews").json()["reviews"]) == 4
    _error(client.post("/api/projects/demo/reviews", json={"pair_ids": [1, 3], "decision": "accept", "reviewer": "cy"}), 409)
    assert client.get("/api/projects/demo/pairs/3").json()["status"] == "new"  # all or none


def test_the_box_list_of_a_pair_worst_first(client):
    pair = client.get("/api/projects/demo/pairs/1").json()
    res = client.get("/api/projects/demo/pairs/1/boxes").json()
    assert res["fit_id"] == pair["fit_id"] and res["has_gt"] is True and res["boxes"]
    epe = [b["epe"] for b in res["boxes"]]
    assert all(e is not None for e in epe) and epe == sorted(epe, reverse=True)
    assert sum(b["n_points"] for b in res["boxes"]) <= pair["fit"]["n_dynamic"]
    assert {"p_m", "speed_m_per_frame", "speed_m_s", "yaw_rate_deg_per_frame", "quality", "centre", "size"} <= set(res["boxes"][0])
    assert "no fit yet" in _error(client.get("/api/projects/demo/pairs/3/boxes"), 409)
    # Focus a box: the view's cameras look at its centre from above and behind it.
    view = _open(client, 1)["view"]
    first = res["boxes"][0]
    focus = client.post(f"/api/viewer/views/{view}/focus", json={"box": first["box"]}).json()
    assert focus["look_at"] == pytest.approx(first["centre"]) and focus["position"][2] > first["centre"][2]
    assert client.get(f"/api/viewer/views/{view}").json()["focus"]["box"] == first["box"]
    assert "is not a box" in _error(client.post(f"/api/viewer/views/{view}/focus", json={"box": 999}), 422)
    bare = _open(client, 3)["view"]
    assert "labelled pair" in _error(client.post(f"/api/viewer/views/{bare}/focus", json={"box": 0}), 422)
    _error(client.get("/api/projects/demo/pairs/99/boxes"), 404)


def test_an_edit_is_a_new_revision_and_a_stale_one_is_refused(client, projects):
    pair = client.get("/api/projects/demo/pairs/1").json()
    base = pair["fit_id"]
    box = client.get("/api/projects/demo/pairs/1/boxes").json()["boxes"][0]
    res = client.post("/api/projects/demo/pairs/1/edits",
                      json={"base_fit_id": base, "author": "ana", "ops": [{"op": "set_static", "box": box["box"]}]})
    assert res.status_code == 201, res.text
    fit, after = res.json()["fit"], res.json()["pair"]
    assert fit["origin"] == "edited" and fit["parent_fit_id"] == base and fit["author"] == "ana"
    assert fit["edit_log"] == [{"op": "set_static", "box": box["box"]}] and after["fit_id"] == fit["id"]
    assert fit["n_dynamic"] < pair["fit"]["n_dynamic"] and fit["state"] == "ok"
    assert fit["next_scan"] == pair["fit"]["next_scan"] is not None  # how the base was labelled
    assert fit["epe3d"] is not None and fit["metrics"]["epe3d"] == pytest.approx(fit["epe3d"])  # recomputed
    assert [f["id"] for f in client.get("/api/projects/demo/pairs/1/fits").json()["fits"]][:2] == [fit["id"], base]
    assert client.get("/api/projects/demo").json()["edited"] == 1
    stale = _error(client.post("/api/projects/demo/pairs/1/edits",
                               json={"base_fit_id": base, "author": "bo", "ops": [{"op": "delete", "box": 0}]}), 409)
    assert f"you edited fit #{base}" in stale and "nothing was saved" in stale
    assert "unknown edit" in _error(client.post("/api/projects/demo/pairs/1/edits", json={
        "base_fit_id": fit["id"], "author": "bo", "ops": [{"op": "paint", "box": 0}]}), 422)
    assert client.get("/api/projects/demo/pairs/1").json()["fit_id"] == fit["id"]  # nothing saved
    # "Fit motion": the box's motion re-fitted to the target with the box held.
    refit = client.post("/api/projects/demo/pairs/1/edits", json={
        "base_fit_id": fit["id"], "author": "ana", "ops": [{"op": "fit_motion", "box": box["box"]}]})
    assert refit.status_code == 201, refit.text
    assert refit.json()["fit"]["parent_fit_id"] == fit["id"] and refit.json()["fit"]["n_dynamic"] > fit["n_dynamic"]


def test_a_decision_names_the_fit_it_judged(client):
    better = client.get("/api/projects/demo/pairs", params={"sort": "quality"}).json()["items"][0]["id"]
    # A decision names the fit it judged: a stale one is a 409 and records nothing.
    fit = client.get(f"/api/projects/demo/pairs/{better}").json()["fit_id"]
    stale = _error(client.post(f"/api/projects/demo/pairs/{better}/reviews",
                               json={"decision": "accept", "reviewer": "cy", "fit_id": fit + 100}), 409)
    assert f"its current one is fit #{fit}" in stale and "nothing was recorded" in stale
    assert client.get(f"/api/projects/demo/pairs/{better}/reviews").json()["reviews"] == []
    ok = client.post(f"/api/projects/demo/pairs/{better}/reviews", json={"decision": "accept", "reviewer": "cy", "fit_id": fit})
    assert ok.status_code == 201 and ok.json()["review"]["fit_id"] == fit
    _error(client.post("/api/projects/demo/reviews", json={"pair_ids": [better], "decision": "accept", "reviewer": "cy",
                                                          "fit_id": fit}), 422)  # one pair at a time


def test_export_from_the_api_writes_the_files(client, projects):
    assert "no accepted pairs" in _error(client.post("/api/projects/demo/exports", json={"name": "x"}), 409)
    client.post("/api/projects/demo/pairs/1/reviews", json={"decision": "accept", "reviewer": "ann"})
    for bad in ("../escape", "a/b", ".hidden", "", "x" * 101):
        _error(client.post("/api/projects/demo/exports", json={"name": bad}), 422)
    _error(client.post("/api/projects/demo/exports", json={"name": "ok", "format": "zip"}), 422)
    _error(client.post("/api/projects/demo/exports", json={"name": "ok", "augment": "nope"}), 422)
    res = client.post("/api/projects/demo/exports", json={"name": "first", "variants": 2, "points": 512})
    assert res.status_code == 202 and res.json()["task"] == "export"
    job = _wait_job(client, res.json()["id"])
    assert job["state"] == "done" and job["progress"] == 1.0 and job["done"] == 1
    out = projects / "demo" / "exports" / "first"
    assert sorted(p.name for p in out.iterdir()) == ["000001_000.npz", "000001_001.npz", "manifest.json"]
    with np.load(out / "000001_001.npz") as z:
        assert z["pc1"].shape == (512, 3) and np.array_equal(z["flow"], z["pc2"] - z["pc1"])
    exports = client.get("/api/projects/demo/exports").json()["exports"]
    assert len(exports) == 1 and exports[0]["n_samples"] == 2 and exports[0]["path"] == str(out.resolve())
    assert client.get(f"/api/projects/demo/exports/{exports[0]['id']}").json()["n_pairs"] == 1
    assert "already exists" in _error(client.post("/api/projects/demo/exports", json={"name": "first"}), 409)
    again = client.post("/api/projects/demo/exports", json={"name": "first", "overwrite": True})
    assert _wait_job(client, again.json()["id"])["state"] == "done"
    _error(client.post("/api/projects/demo/exports", json={"name": "ok", "points": "most"}), 422)
    _error(client.post("/api/projects/demo/exports", json={"name": "ok", "points": -1}), 422)
    every = client.post("/api/projects/demo/exports", json={"name": "every", "points": "all"})
    assert _wait_job(client, every.json()["id"])["state"] == "done"
    with np.load(projects / "demo" / "exports" / "every" / "000001_000.npz") as z:
        assert len(z["pc1"]) > 512


def test_optimise_job_records_a_new_fit_and_cancel(client, projects):
    old = client.get("/api/projects/demo/pairs/1").json()["fit_id"]
    res = client.post("/api/projects/demo/pairs/1/fits", json={"iterations": 6})
    assert res.status_code == 202
    job = _wait_job(client, res.json()["id"])
    assert job["state"] == "done" and job["task"] == "optimise" and job["kind"] == "label" and job["progress"] == 1.0
    assert job["live"]["iteration"] == 5 and job["live"]["iterations"] == 6
    pair = client.get("/api/projects/demo/pairs/1").json()
    assert pair["fit_id"] == job["live"]["fit_id"] != old and pair["fit"]["config"]["optimize"]["iterations"] == 6
    assert pair["status"] == "labelled" and pair["fit"]["epe3d"] is not None
    assert "not running" in _error(client.post(f"/api/projects/demo/jobs/{job['id']}/cancel"), 409)

    # A long run is listed as running (from the store) and stops when cancelled.
    res = client.post("/api/projects/demo/pairs/2/fits", json={"iterations": 5000})
    job_id = res.json()["id"]
    running = client.get("/api/projects/demo/jobs", params={"state": "running"}).json()["jobs"]
    assert [j["id"] for j in running] == [job_id]
    assert "already running" in _error(client.post("/api/projects/demo/pairs/1/fits", json={"iterations": 5}), 409)
    assert client.post(f"/api/projects/demo/jobs/{job_id}/cancel").json()["cancel_requested"] is True
    done = _wait_job(client, job_id)
    assert done["state"] == "cancelled"
    after = client.get("/api/projects/demo/pairs/2").json()
    assert after["status"] == "labelled" and after["fit"]["state"] == "ok"  # keeps its earlier fit
    fits = client.get("/api/projects/demo/pairs/2/fits").json()["fits"]
    assert fits[0]["state"] == "interrupted" and fits[1]["id"] == after["fit_id"]
    _error(client.post("/api/projects/demo/jobs/999/cancel"), 404)


def test_label_job_labels_the_pending_pair(client):
    res = client.post("/api/projects/demo/jobs/label", json={})
    assert res.status_code == 202 and res.json()["task"] == "label"
    job = _wait_job(client, res.json()["id"], timeout=120)
    assert job["state"] == "done" and (job["total"], job["done"]) == (1, 1)
    pair = client.get("/api/projects/demo/pairs/3").json()
    assert pair["status"] == "labelled" and pair["quality"] is not None
    nothing = _wait_job(client, client.post("/api/projects/demo/jobs/label").json()["id"])
    assert nothing["state"] == "done" and nothing["total"] == 0


def test_viewer_off_still_serves_the_api(projects):
    with api_client(_app(projects, viewer=False)) as c:
        assert c.get("/api/viewer").json() == {"running": False}
        assert c.get("/api/health").json()["viewer_port"] is None
        assert "viewer" in _error(c.post("/api/projects/demo/pairs/1/view"), 409)
        assert c.get("/api/projects/demo/pairs").json()["total"] == 3


def test_pages_and_static_files(client):
    for url in ("/", "/projects/demo", "/projects/demo/pairs/1"):
        res = client.get(url)
        assert res.status_code == 200 and res.headers["content-type"].startswith("text/html")
    assert "review.js" in client.get("/projects/demo/pairs/1").text
    assert client.get("/static/app.js").status_code == 200
    _error(client.get("/static/../app/main.py"), 404)


def test_explicit_project_paths_and_settings_from_the_environment(tmp_path, projects, monkeypatch):
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(projects / "demo", elsewhere / "drive7")
    with api_client(_app(tmp_path / "empty", project_paths=(elsewhere / "drive7",))) as c:
        assert [p["name"] for p in c.get("/api/projects").json()["projects"]] == ["drive7"]
        assert c.get("/api/projects/drive7/pairs").json()["total"] == 3
        _error(c.get("/api/projects/demo"), 404)
    from app.web.state import ProjectRegistry

    shutil.copytree(projects / "demo", tmp_path / "other" / "drive7")
    with pytest.raises(ValueError, match="both named"):
        ProjectRegistry(tmp_path, (elsewhere / "drive7", tmp_path / "other" / "drive7"))
    with pytest.raises(LookupError, match="no sfl project"):
        ProjectRegistry(tmp_path, (tmp_path / "not-a-project",))
    monkeypatch.setenv("SFL_PORT", "9123")
    monkeypatch.setenv("SFL_PROJECT_PATHS", f'["{elsewhere / "drive7"}"]')
    s = Settings()
    assert s.port == 9123 and s.project_paths == (elsewhere / "drive7",) and s.host == "127.0.0.1"


def test_reoptimise_streams_to_the_viewer_and_the_gui_button_starts_it(client):
    web = client.app.state.web
    view = _open(client, 1)
    other = _open(client, 2)
    with ViewerTab(web.viewer, view["path"]) as tab:
        job = _wait_job(client, client.post("/api/projects/demo/pairs/1/fits", json={"iterations": 20}).json()["id"])
        assert job["state"] == "done" and job["live"]["updates"] >= 1
        shown = client.get(f"/api/viewer/views/{view['view']}").json()
        assert shown["pair"]["fit_id"] == job["live"]["fit_id"]  # the view shows the new fit afterwards
        assert {"/pair/boxes", "/pair/warped", "/pair/preview"} <= set(shown["nodes"])
        assert "done: fit" in tab.tab.opt_md.content
        assert client.get(f"/api/viewer/views/{other['view']}").json()["fit_id"] == other["info"]["fit_id"]
        tab.tab.reoptimise_button.value = True  # a click on the "Re-optimise" button of the tab's panel
        assert "Re-optimising pair 1" in tab.tab.opt_md.content
    started = client.get("/api/projects/demo/jobs").json()["jobs"][0]
    assert started["id"] != job["id"] and started["task"] == "optimise" and started["params"]["pairs"] == [1]
    assert _wait_job(client, started["id"])["state"] == "done"


def test_stopping_the_server_cancels_its_jobs(projects):
    with api_client(_app(projects)) as c:
        job_id = c.post("/api/projects/demo/pairs/2/fits", json={"iterations": 5000}).json()["id"]
        t0 = time.perf_counter()
    assert time.perf_counter() - t0 < 12
    with Store.open(projects / "demo") as store:
        assert store.jobs.get(job_id)["state"] == "cancelled"
        assert store.pairs.get(2)["status"] == "labelled"


def test_serve_helpers_and_a_served_project(tmp_path, projects):
    import json
    import os
    import signal
    import socket
    import subprocess
    import sys
    import urllib.request

    from app.errors import InvalidArgument, ProjectNotFound
    from app.web.serve import check_port_free, project_url, serve

    assert project_url("0.0.0.0", 8000, "demo") == "http://127.0.0.1:8000/projects/demo"
    assert project_url("127.0.0.1", 9000) == "http://127.0.0.1:9000/"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        with pytest.raises(InvalidArgument, match="cannot listen"):
            check_port_free("127.0.0.1", busy.getsockname()[1])
    with pytest.raises(ProjectNotFound):
        serve([tmp_path / "nothing"], port=0)

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = f"from app.web.serve import serve; serve([{str(projects / 'demo')!r}], port={port}, viser_port=0)"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        lines = []
        deadline = time.monotonic() + 60
        while not any("press Ctrl-C" in line for line in lines):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
            lines.append(proc.stdout.readline())
        printed = next(line for line in lines if line.startswith("sfl web tool: "))
        assert printed.startswith(f"sfl web tool: http://127.0.0.1:{port}/projects/demo?token=")
        token = printed.strip().rsplit("token=", 1)[1]
        assert len(token) >= 30  # a fresh secret, made at start
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/api/projects/demo")
        assert refused.value.code == 401
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/projects/demo", headers={"Authorization": f"Bearer {token}"})
        with urllib.request.urlopen(req) as res:
            assert json.load(res)["pairs"] == 3
    finally:
        os.kill(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "sfl web tool stopped" in out and "Traceback" not in out


def test_editing_in_a_view_live_then_saved_as_a_revision(client, projects):
    web = client.app.state.web
    view = _open(client, 1)
    v = f"/api/viewer/views/{view['view']}"
    before = client.get(f"{v}/draft").json()
    assert before["draft"] is None and before["fit_id"] == view["info"]["fit_id"] and before["boxes"]
    box = before["boxes"][0]["box"]
    with ViewerTab(web.viewer, view["path"]) as tab:
        sel = client.post(f"{v}/select", json={"box": box}).json()
        assert sel["selected"] == box and sel["box"]["kept"] is True
        assert tab.tab.box_number.value == box and "/edit/box" in tab.tab.handles and "/edit/ghost" in tab.tab.handles
        assert tab.tab.size.value == pytest.approx(tuple(sel["box"]["size"]))
        # A wrong motion makes the quality worse at once; undo brings it back; redo again.
        wrong = client.post(f"{v}/draft/ops", json={"ops": [{"op": "set_motion", "box": box, "dx": 1.0, "dy": 0.0,
                                                             "dyaw": 0.0}]}).json()
        assert wrong["draft"]["n_ops"] == 1 and wrong["quality"] > before["quality"] + 0.005
        assert wrong["box"]["motion"]["dx"] == pytest.approx(1.0) and wrong["version"] > before["version"]
        assert tab.tab.motion.value[0] == pytest.approx(1.0)  # the tab's fields follow
        warped = tab.tab.handles["/pair/warped"].points.copy()
        undone = client.post(f"{v}/draft/undo").json()
        assert undone["quality"] == pytest.approx(before["quality"]) and undone["draft"]["can_redo"]
        assert not np.allclose(tab.tab.handles["/pair/warped"].points, warped)
        assert client.post(f"{v}/draft/redo").json()["quality"] == pytest.approx(wrong["quality"])
        assert "nothing to redo" in _error(client.post(f"{v}/draft/redo"), 422)
        fitted = client.post(f"{v}/draft/ops", json={"ops": [{"op": "fit_motion", "box": box}]}).json()
        assert fitted["quality"] < wrong["quality"] and fitted["draft"]["n_ops"] == 2
        # A box added from a template is selected; bad operations are refused with one error shape.
        added = client.post(f"{v}/draft/ops", json={"ops": [{"op": "add_box", "template": "pedestrian", "x": 5.0,
                                                             "y": 5.0}]}).json()
        assert added["box"]["box"] == added["selected"] and added["box"]["size"] == [0.8, 0.8, 1.8]
        assert tab.tab.box_number.value == added["selected"]
        assert "between 0.05" in _error(client.post(f"{v}/draft/ops", json={"ops": [
            {"op": "set_box", "box": box, "length": -2}]}), 422)
        assert "names box" in _error(client.post(f"{v}/draft/ops", json={"ops": [{"op": "delete", "box": 999}]}), 422)
        _error(client.post(f"{v}/draft/ops", json={"ops": []}), 422)
        assert "is not a box" in _error(client.post(f"{v}/select", json={"box": 999}), 422)
        # Save: a new edited revision whose parent is the base; the view shows it, no draft left.
        saved = client.post(f"{v}/draft/save", json={"author": "ann"})
        assert saved.status_code == 201, saved.text
        fit = saved.json()["fit"]
        assert fit["origin"] == "edited" and fit["parent_fit_id"] == before["fit_id"] and fit["author"] == "ann"
        assert [op["op"] for op in fit["edit_log"]] == ["set_motion", "fit_motion", "add_box"]
        assert fit["quality"] == pytest.approx(added["quality"], abs=1e-9)  # what was saved is what was seen
        after = client.get(f"{v}/draft").json()
        assert after["draft"] is None and after["fit_id"] == fit["id"]
        assert "no unsaved edits" in _error(client.post(f"{v}/draft/save", json={"author": "ann"}), 422)
    with Store.open(projects / "demo") as store:
        assert store.fits.get(before["fit_id"])["id"] == before["fit_id"]  # the earlier revision is kept


def test_edits_of_a_pair_relabelled_meanwhile_are_kept_but_not_saved(client):
    view = _open(client, 1)
    v = f"/api/viewer/views/{view['view']}"
    box = client.get(f"{v}/draft").json()["boxes"][0]["box"]
    client.post(f"{v}/draft/ops", json={"ops": [{"op": "set_static", "box": box}]})
    other = _open(client, 1)  # a second reviewer edits the same pair and saves first
    o = f"/api/viewer/views/{other['view']}"
    client.post(f"{o}/draft/ops", json={"ops": [{"op": "delete", "box": box}]})
    assert client.post(f"{o}/draft/save", json={"author": "bob"}).status_code == 201
    mine = client.get(f"{v}/draft").json()
    assert mine["draft"]["n_ops"] == 1 and "now has fit" in mine["draft"]["stale"]
    assert "changed since you opened it" in _error(client.post(f"{v}/draft/save", json={"author": "ann"}), 409)
    discarded = client.delete(f"{v}/draft").json()
    assert discarded["draft"] is None and discarded["fit_id"] == client.get("/api/projects/demo/pairs/1").json()["fit_id"]


def test_integers_beyond_the_store_names_in_full_and_methods(client):
    big = 2**63
    for method, url, body in (
        ("GET", f"/api/projects/demo/pairs/next?after={big}", None),
        ("POST", "/api/projects/demo/reviews", {"pair_ids": [big], "decision": "accept", "reviewer": "x"}),
        ("POST", "/api/projects/demo/jobs/label", {"pair_ids": [1, big]}),
        ("POST", "/api/projects/demo/pairs/1/reviews", {"decision": "accept", "reviewer": "x", "fit_id": big}),
        ("POST", "/api/projects/demo/pairs/1/edits", {"base_fit_id": big, "author": "x", "ops": [{"op": "delete", "box": 0}]}),
        ("GET", f"/api/projects/demo/pairs/{big}", None),
    ):
        res = client.request(method, url, json=body)
        assert res.status_code == 422, (url, res.status_code, res.text)
        assert res.json()["ok"] is False and "less than or equal" in res.json()["error"]
    # A name with a final newline is not a name.
    assert "invalid export name" in _error(client.post("/api/projects/demo/exports", json={"name": "evil\n"}), 422)
    _error(client.get("/api/projects/demo%0A"), 422)
    # Many unknown ids: the message names a few and counts the rest.
    res = client.post("/api/projects/demo/reviews", json={"pair_ids": list(range(1000, 101_000)), "decision": "reject",
                                                          "reviewer": "x"})
    assert res.status_code == 404 and len(res.text) < 500 and "99,990 more" in res.json()["error"]
    # 405 says what is allowed; HEAD is answered like GET, without a body.
    res = client.post("/api/health")
    assert res.status_code == 405 and res.headers["allow"] == "GET" and "allowed: GET" in res.json()["error"]
    head = client.head("/api/projects/demo/pairs")
    assert head.status_code == 200 and head.content == b"" and int(head.headers["content-length"]) > 0
    assert client.head("/projects/demo").status_code == 200
    schema = client.get("/openapi.json").json()
    responses = schema["paths"]["/api/projects/{project}/pairs/{pair_id}"]["get"]["responses"]
    assert {"400", "404", "405", "422", "503"} <= set(responses)


def test_an_acknowledged_review_survives_the_server_killed_right_after(projects):
    """kill -9 of the server the moment its 201 arrives: the review is in the store. (Against a
    power cut the store commits with synchronous = FULL, checked here too.)"""
    import json
    import os
    import signal
    import socket
    import subprocess
    import sys
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = (f"from app.web.serve import serve; serve([{str(projects / 'demo')!r}], port={port}, viser_port=0, "
            f"token={TEST_TOKEN!r})")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        deadline = time.monotonic() + 60
        while "press Ctrl-C" not in proc.stdout.readline():
            assert time.monotonic() < deadline and proc.poll() is None
        acknowledged = []
        for k in range(5):
            req = urllib.request.Request(
                f"http://127.0.0.1:{port}/api/projects/demo/pairs/1/reviews", method="POST",
                data=json.dumps({"decision": "accept" if k % 2 else "reject", "reviewer": f"r{k}"}).encode(),
                headers={"Authorization": f"Bearer {TEST_TOKEN}", "Content-Type": "application/json"})
            with urllib.request.urlopen(req) as res:
                assert res.status == 201
                acknowledged.append(json.load(res)["review"]["id"])
        os.kill(proc.pid, signal.SIGKILL)  # right after the last 201
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    with Store.open(projects / "demo") as store:
        kept = {r["id"] for r in store.reviews.select(1)}
        assert set(acknowledged) <= kept and store.integrity_check() == "ok"
        assert store.db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        reviews = store.reviews.select(1)
        assert [r["id"] for r in reviews] == sorted((r["id"] for r in reviews), reverse=True)
        times = [r["created_at"] for r in reviews]
        assert times == sorted(times, reverse=True)  # id order and time order agree


def test_a_wal_deleted_under_the_running_server_gets_a_503_naming_the_database(projects):
    import os

    root = projects / "demo"
    held = Store.open(root)  # a long-lived connection, as a running label job holds one
    held.summary()
    try:
        with api_client(_app(projects, viewer=False)) as c:
            acknowledged = [c.post("/api/projects/demo/pairs/1/reviews", json={"decision": "accept", "reviewer": f"r{k}"})
                            .json()["review"]["id"] for k in range(10)]
            assert (root / "project.db-wal").stat().st_size > 0
            os.remove(root / "project.db-wal")
            for res in (c.post("/api/projects/demo/pairs/1/reviews", json={"decision": "reject", "reviewer": "x"}),
                        c.get("/api/projects/demo/reviews"), c.get("/api/projects/demo")):
                assert res.status_code == 503, res.text
                assert "project.db could not be read or written" in res.json()["error"]
    finally:
        held.close()  # its open handle on the deleted WAL checkpoints what it holds
    with Store.open(root) as store:
        assert set(acknowledged) <= {r["id"] for r in store.reviews.select(1)} and store.integrity_check() == "ok"
