"""Property test over the admin API's own OpenAPI schema (schemathesis-style, with hypothesis):
every operation the schema lists is called on a real server with generated path, query, header
and body values, conforming and not; the API must never answer 5xx, every 4xx carries a JSON
``detail``, and a mutation never succeeds without the bearer token.

`test_admin_api_property_quick` (100 requests) is in the quick suite; the slow one sends 3,000.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import quote

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

ADMIN_TOKEN = "test-admin-token-0123456789"  # the edge fixtures' configured token

JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),  # fmt: skip
    max_leaves=8,
)
ODD_TEXT = st.one_of(
    st.text(max_size=80),
    st.sampled_from(["", "nan", "inf", "-1", "1e400", "0001-01-01", "9999-12-31T23:59:59",
                     "2020-02-30", "pair-0", "a" * 65, "../..", "%00", "drl", "fixed:0",
                     "fixed:9999999999999999999", "random:-1", "greedy:nan", "full"]),
)  # fmt: skip


def _value(schema: dict[str, Any]) -> st.SearchStrategy[Any]:
    """A value for one parameter: often of its schema type, often not."""
    options: list[st.SearchStrategy[Any]] = [ODD_TEXT]
    types = {s.get("type") for s in schema.get("anyOf", [schema])}
    if "integer" in types:
        options.append(st.integers(-(2**70), 2**70))
    if "number" in types:
        options.append(st.floats())
    if "string" in types and "pattern" in schema:
        options.append(st.from_regex(schema["pattern"], fullmatch=True))
    return st.one_of(options)


def _operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (path, method.upper(), op)
        for path, item in spec["paths"].items()
        for method, op in item.items()
        if method in ("get", "put", "post", "delete", "patch")
    ]


@st.composite
def request(draw: Any, ops: list[tuple[str, str, dict[str, Any]]]) -> dict[str, Any]:
    path, method, op = draw(st.sampled_from(ops))
    if draw(st.integers(0, 9)) == 0:  # sometimes a method the path does not have
        method = draw(st.sampled_from(["GET", "PUT", "POST", "DELETE", "PATCH"]))
    url, params, headers = path, {}, {}
    for p in op.get("parameters", []):
        if p["in"] == "path":
            v = draw(_value(p["schema"]))
            url = url.replace("{" + p["name"] + "}", quote(str(v), safe="") or "x")
        elif p["in"] == "query" and draw(st.booleans()):
            params[p["name"]] = str(draw(_value(p["schema"])))
    auth = draw(st.sampled_from(["none", "right", "wrong", "garbage"]))
    if auth == "right":
        headers["Authorization"] = f"Bearer {ADMIN_TOKEN}"
    elif auth == "wrong":
        wrong = draw(st.text(alphabet="abcdef0123", min_size=1, max_size=40))
        headers["Authorization"] = f"Bearer {wrong}"
    elif auth == "garbage":
        # (no leading/trailing whitespace: the HTTP client itself refuses such header values)
        garbage = draw(st.text(alphabet="Bearer xyz:\t", max_size=20))
        headers["Authorization"] = garbage.strip()
    body: Any = None
    kind = draw(st.sampled_from(["none", "json", "strategy", "raw"]))
    if kind == "json":
        body = draw(JSON)
    elif kind == "strategy":
        body = {"strategy": draw(ODD_TEXT)}
    raw = draw(st.binary(max_size=64)) if kind == "raw" else None
    return {"method": method, "url": url, "params": params, "headers": headers, "json": body,
            "content": raw, "auth": auth}  # fmt: skip


def _run(edge: Any, n: int) -> None:
    spec = httpx.get(f"{edge.admin_url}/openapi.json").json()
    ops = _operations(spec)
    assert {"/v1/stats", "/v1/pairs/{pair_id}/strategy", "/v1/episodes"} <= {o[0] for o in ops}
    seen: dict[int, int] = {}
    client = httpx.Client(base_url=edge.admin_url, timeout=30)

    @settings(max_examples=n, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(request(ops))
    def prop(req: dict[str, Any]) -> None:
        kwargs: dict[str, Any] = {"params": req["params"], "headers": req["headers"]}
        if req["content"] is not None:
            kwargs["content"] = req["content"]
        elif req["json"] is not None:
            kwargs["json"] = req["json"]
        r = client.request(req["method"], req["url"], **kwargs)
        seen[r.status_code] = seen.get(r.status_code, 0) + 1
        assert r.status_code < 500, (req, r.status_code, r.text[:300])
        if 400 <= r.status_code < 500:
            assert "detail" in r.json(), (req, r.text[:300])
        if req["method"] == "PUT" and r.status_code < 300:
            assert req["auth"] == "right", req  # no mutation without the token

    try:
        prop()
    finally:
        client.close()
    assert httpx.get(f"{edge.admin_url}/healthz").json()["status"] == "ok"
    assert sum(seen.values()) >= n
    assert any(c < 300 for c in seen) and 401 in seen and 422 in seen, seen
    print(f"admin property test: {sum(seen.values())} requests, statuses {sorted(seen.items())}")


@pytest.fixture
def busy_edge(start_edge, connect, report_episode):
    """An edge with a pair, slots and an episode, so reads have something to return."""
    edge = start_edge(default_strategy="fixed:6")
    pair = connect(edge, "pair-0")
    pair["front"].send(0), pair["rear"].send(0)
    pair["front"].stream.recv(), pair["rear"].stream.recv()
    report_episode(pair["front"], 1, "success", "success", 1)
    return edge


def test_admin_api_property_quick(busy_edge) -> None:
    _run(busy_edge, 100)


@pytest.mark.slow
def test_admin_api_property_3000(busy_edge) -> None:
    _run(busy_edge, 3000)
