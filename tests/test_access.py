"""Who may use the web tool (app.web.access): the token on every request, the cookie a link with
the token sets, the Host allow-list, cross-site requests refused, network binding refused without
a token. Through TestClient on a real project; the 3D view's websocket in test_viewer.py."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from web_helpers import TEST_TOKEN, api_client, make_project

from app.web.main import create_app
from app.web.settings import Settings


@pytest.fixture(scope="module")
def projects(tmp_path_factory):
    root = tmp_path_factory.mktemp("access") / "projects"
    make_project(root, "demo", n_pairs=2, labelled=1)
    return root


@pytest.fixture(scope="module")
def app(projects):
    return create_app(Settings(projects_dir=projects, viewer=False, label_engine="inline", token=TEST_TOKEN))


def test_without_the_token_nothing_is_served(app):
    with TestClient(app, base_url="http://127.0.0.1") as c:
        for url in ("/api/projects", "/api/health", "/api/projects/demo/pairs/1", "/openapi.json", "/static/app.js"):
            res = c.get(url)
            assert res.status_code == 401 and res.json()["ok"] is False and "access token" in res.json()["error"], url
        page = c.get("/projects/demo")
        assert page.status_code == 401 and "text/html" in page.headers["content-type"] and "?token=" in page.text
        assert c.post("/api/projects/demo/jobs/label", json={}).status_code == 401
        assert c.get("/api/projects", headers={"Authorization": "Bearer wrong-token-0123456789"}).status_code == 401
        assert c.get("/api/projects", cookies={"sfl_token": "wrong"}).status_code == 401


def test_the_link_with_the_token_sets_a_strict_httponly_cookie(app):
    with TestClient(app, base_url="http://127.0.0.1", follow_redirects=False) as c:
        res = c.get(f"/projects/demo?token={TEST_TOKEN}&x=1")
        assert res.status_code == 303 and res.headers["location"] == "/projects/demo?x=1"
        cookie = res.headers["set-cookie"]
        assert f"sfl_token={TEST_TOKEN}" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        assert c.get("/projects/demo").status_code == 200  # the cookie is enough now
        assert c.get("/api/projects").json()["projects"][0]["name"] == "demo"
    with TestClient(app, base_url="http://127.0.0.1") as c:  # an API call with the token in the query
        assert c.get(f"/api/projects?token={TEST_TOKEN}").status_code == 200


def test_unknown_hosts_and_cross_site_requests_are_refused(app):
    with api_client(app) as c:
        assert c.get("/api/projects").status_code == 200
        rebound = c.get("/api/projects", headers={"Host": "evil.example:8000"})
        assert rebound.status_code == 400 and "unknown Host" in rebound.json()["error"]
        assert c.get("/api/projects", headers={"Host": "localhost:8000"}).status_code == 200
        assert c.get("/api/projects", headers={"Host": "[::1]:8000"}).status_code == 200
        # A page of another site posting a form or a fetch with the reviewer's cookie.
        form = c.post("/api/projects/demo/reviews", content=b"decision=accept&reviewer=x",
                      headers={"Origin": "http://evil.example", "Content-Type": "application/x-www-form-urlencoded"})
        assert form.status_code == 403 and "another site" in form.json()["error"]
        fetch = c.post("/api/projects/demo/pairs/1/reviews", json={"decision": "accept", "reviewer": "x"},
                       headers={"Origin": "http://evil.example"})
        assert fetch.status_code == 403
        same = c.post("/api/projects/demo/pairs/1/reviews", json={"decision": "reject", "reviewer": "x"},
                      headers={"Origin": "http://127.0.0.1"})
        assert same.status_code == 201
        # Reads from another origin are not state changes; the browser's CORS keeps their answers.
        assert c.get("/api/projects", headers={"Origin": "http://evil.example"}).status_code == 200


def test_a_network_address_needs_a_token(projects, tmp_path):
    from app.errors import InvalidArgument
    from app.web.serve import serve

    with pytest.raises(ValueError, match="exposes the web tool"):
        create_app(Settings(projects_dir=projects, host="0.0.0.0", viewer=False))
    with pytest.raises(InvalidArgument, match="--token"):
        serve([projects / "demo"], host="0.0.0.0", port=0)
    open_app = create_app(Settings(projects_dir=projects, host="0.0.0.0", viewer=False, token=TEST_TOKEN))
    with TestClient(open_app, base_url="http://sfl-box.lan:8000",
                    headers={"Authorization": f"Bearer {TEST_TOKEN}"}) as c:
        assert c.get("/api/projects").status_code == 200  # any name reaches it; the token still guards it
    with pytest.raises(ValueError):
        Settings(token="short")


def test_reviewer_accounts_record_who_is_logged_in(projects, tmp_path):
    from app.store import Store
    from app.web.access import load_users

    users = tmp_path / "users.txt"
    users.write_text("# reviewers\nann-token-0123456789 Ann Lee\n\nbob-token-0123456789 Bob\n")
    assert load_users(users) == {"ann-token-0123456789": "Ann Lee", "bob-token-0123456789": "Bob"}
    for text, says in (("short Ann\n", "line 1: a token"), ("ann-token-0123456789\n", "line 1: give the reviewer"),
                       ("ann-token-0123456789 A\nann-token-0123456789 B\n", "line 2: this token is already")):
        bad = tmp_path / "bad.txt"
        bad.write_text(text)
        with pytest.raises(ValueError, match=says):
            load_users(bad)
    app = create_app(Settings(projects_dir=projects, host="0.0.0.0", viewer=False, users_file=users))  # no --token
    with TestClient(app, base_url="http://127.0.0.1") as c:
        ann = {"Authorization": "Bearer ann-token-0123456789"}
        assert c.get("/api/whoami", headers=ann).json() == {"user": "Ann Lee"}
        assert c.get("/api/projects").status_code == 401
        res = c.post("/api/projects/demo/pairs/1/reviews", headers=ann, json={"decision": "reject", "reviewer": "Mallory"})
        assert res.status_code == 201 and res.json()["review"]["reviewer"] == "Ann Lee"  # the login, not the field
        res = c.post("/api/projects/demo/pairs/1/reviews", headers={"Authorization": "Bearer bob-token-0123456789"},
                     json={"decision": "reject"})
        assert res.status_code == 201 and res.json()["review"]["reviewer"] == "Bob"
    with Store.open(projects / "demo") as store:
        assert [r["reviewer"] for r in store.reviews.select(1)][:2] == ["Bob", "Ann Lee"]
    with api_client(create_app(Settings(projects_dir=projects, viewer=False, token=TEST_TOKEN))) as c:
        assert c.get("/api/whoami").json() == {"user": None}  # the tool's own token names nobody
        assert "reviewer" in c.post("/api/projects/demo/pairs/1/reviews", json={"decision": "reject"}).json()["error"]
