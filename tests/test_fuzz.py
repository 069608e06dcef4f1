"""A bounded property-based fuzz of the JSON API against a real project: every route of the
OpenAPI schema, with path, query and body values drawn by hypothesis (huge and negative integers,
odd text, wrong types, random JSON bodies). No answer may be a 5xx, and every error has the one
shape. Routes that start work (label, export, re-optimise) run on a two-pair project."""

from __future__ import annotations

import json
from urllib.parse import quote

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from web_helpers import TEST_TOKEN, api_client, make_project

from app.web.main import create_app
from app.web.settings import Settings

INTS = st.one_of(st.integers(-5, 5), st.integers(min_value=2**62, max_value=2**70), st.integers(-(2**70), -1),
                 st.integers(0, 10_000))
TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=30)
SCALARS = st.one_of(INTS, TEXT, st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.none())
JSON = st.recursive(SCALARS, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                    st.dictionaries(TEXT, kids, max_size=4)), max_leaves=12)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz") / "projects"
    make_project(root, "demo", n_pairs=2, labelled=1)
    app = create_app(Settings(projects_dir=root, viser_port=0, label_engine="inline", label_workers=1,
                              token=TEST_TOKEN))
    with api_client(app) as c:
        yield c


def _operations(client) -> list[tuple[str, str, dict]]:
    schema = client.get("/openapi.json").json()
    return [(path, method.upper(), op) for path, ops in sorted(schema["paths"].items())
            for method, op in sorted(ops.items())]


def _value(draw, param: dict):
    kind = (param.get("schema") or {}).get("type")
    if param["name"] == "project":  # mostly the real project, so the route's own checks run
        return draw(st.one_of(st.just("demo"), st.just("demo"), TEXT.filter(lambda t: "/" not in t and t not in (".", ".."))))
    if kind == "integer":
        return draw(INTS)
    return draw(st.one_of(SCALARS, TEXT))


@st.composite
def requests(draw, ops):
    path, method, op = draw(st.sampled_from(ops))
    url = path
    query = {}
    for param in op.get("parameters", []):
        if param["in"] == "path":
            v = _value(draw, param)
            url = url.replace("{" + param["name"] + "}", quote(str(v), safe="") or "x")
        elif param["in"] == "query" and draw(st.booleans()):
            query[param["name"]] = str(_value(draw, param))
    body = None
    if "requestBody" in op:
        body = draw(st.one_of(JSON, st.dictionaries(st.sampled_from(
            ["pair_ids", "decision", "reviewer", "fit_id", "name", "ops", "box", "view", "threshold", "points",
             "variants", "seed", "base_fit_id", "author", "iterations", "preset", "layers", "colour_mode"]),
            JSON, max_size=5)))
    return method, url, query, body


def test_no_route_answers_with_a_server_error(client):
    ops = _operations(client)
    assert len(ops) >= 35
    seen: dict[int, int] = {}

    @settings(max_examples=400, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(requests(ops))
    def one(req):
        method, url, query, body = req
        content = None if body is None else json.dumps(body).encode()  # NaN / Infinity as a careless client sends them
        res = client.request(method, url, params=query, content=content,
                             headers=None if body is None else {"Content-Type": "application/json"})
        seen[res.status_code] = seen.get(res.status_code, 0) + 1
        assert res.status_code < 500, (method, url, query, body, res.status_code, res.text[:300])
        if res.status_code >= 400:
            err = res.json()
            assert err["ok"] is False and err["status"] == res.status_code and isinstance(err["error"], str)
            assert len(err["error"]) <= 2100

    one()
    print(f"API fuzz: {sum(seen.values())} requests over {len(ops)} operations, statuses {sorted(seen.items())}")
    assert sum(seen.values()) == 400 and any(code < 300 for code in seen) and 422 in seen
