"""The API reference works offline and names things well: /docs and /redoc load their assets
from the service itself, operationIds are readable, and the documented examples answer on the
served demo site."""

from __future__ import annotations

import re

import pytest

_URL_ATTR = re.compile(r"""(?:src|href)\s*=\s*['"]?([^'"\s>]+)""", re.I)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_reference_no_external_host(tiny_client, page):
    r = tiny_client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert not re.search(r"https?://|(?<![:\w])//[\w.-]+\.\w", html), re.findall(r"https?://[^\s'\"]+", html)
    refs = [u.strip("'\"") for u in _URL_ATTR.findall(html) if u.startswith("/")]
    assert any(u.endswith(".js") for u in refs), refs
    for u in refs:  # every asset the page needs is served here
        assert tiny_client.get(u).status_code == 200, u
    assert "/openapi.json" in html


def test_operation_ids_are_readable(tiny_client):
    spec = tiny_client.get("/openapi.json").json()
    ids = [op["operationId"] for path in spec["paths"].values() for op in path.values()]
    assert len(ids) == len(set(ids))
    for i in ids:
        assert re.fullmatch(r"[a-z][a-z0-9_]*", i) and "_v1_" not in i, i
        assert not re.search(r"_(get|post|put|delete)$", i), i
    assert {"query", "list_sites", "get_site"} <= set(ids)


def test_documented_examples_answer_on_the_demo_site(tiny_client):
    from app.schemas import QueryResponse

    op = tiny_client.get("/openapi.json").json()["paths"]["/v1/query"]["post"]
    examples = op["requestBody"]["content"]["application/json"]["examples"]
    assert len(examples) >= 3
    for name, ex in examples.items():
        r = tiny_client.post("/v1/query", json=ex["value"])
        assert r.status_code == 200, (name, r.text)
        assert ex["value"]["site_id"] == "sim-tiny"
    answer = op["responses"]["200"]["content"]["application/json"]["example"]
    QueryResponse.model_validate(answer)
    first = next(iter(examples.values()))["value"]
    live = tiny_client.post("/v1/query", json=first).json()
    assert answer["goal"]["node_id"] == live["goal"]["node_id"] and answer["site_id"] == live["site_id"]


def test_api_doc_names_every_answer_field():
    """docs/api.md documents every field of the query answer (its response models)."""
    from pathlib import Path

    from pydantic import BaseModel

    from app.schemas import QueryResponse

    doc = (Path(__file__).resolve().parents[2] / "docs" / "api.md").read_text()
    seen: set[type] = set()

    def fields(model: type[BaseModel]):
        if model in seen:
            return
        seen.add(model)
        for name, info in model.model_fields.items():
            yield name
            for t in _models_in(info.annotation):
                yield from fields(t)

    import re

    lines = [line for line in doc.splitlines() if not line.lstrip().startswith("```")]  # inline code, per line
    named = {w for line in lines for span in re.findall(r"`([^`]+)`", line)
             for w in re.findall(r"[A-Za-z_][A-Za-z0-9_]*", span)}
    missing = sorted(set(fields(QueryResponse)) - named)
    assert not missing, missing


def _models_in(annotation) -> list[type]:
    from typing import get_args

    from pydantic import BaseModel

    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for a in get_args(annotation) for m in _models_in(a)]


def test_readme_curl_body_answers(tiny_client):
    """The README's curl body is a valid query whose start lies on the demo maps (it is written for
    sim-small, 7.7..122 m; its start is inside the tiny site too, which the tests serve)."""
    import json
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    m = re.search(r"curl -s localhost:8000/v1/query -H 'content-type: application/json' -d '(\{.*?\})'\n", readme,
                  re.S)
    assert m, "the README's query curl is missing"
    body = json.loads(m.group(1))
    assert body["site_id"] == "sim-small" and body["start"]["header"]["frame_id"] == "map"
    r = tiny_client.post("/v1/query", json={**body, "site_id": "sim-tiny"})
    assert r.status_code == 200, r.text
    assert r.json()["start"]["distance_to_graph_m"] < 5.0


def _doc_files():
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def test_every_error_code_is_in_the_api_error_table():
    """docs/api.md's error table names every code the service can answer with (app/errors.py)."""
    from pathlib import Path

    from app.errors import PROBLEM_TYPES

    text = (Path(__file__).resolve().parents[2] / "docs" / "api.md").read_text()
    rows = set(re.findall(r"^\| `([A-Z_]+)`(?: / `([A-Z_]+)`)? \| \d{3}", text, re.M))
    documented = {c for pair in rows for c in pair if c}
    missing = sorted(set(PROBLEM_TYPES) - documented)
    assert not missing, f"error codes missing from docs/api.md: {missing}"


def test_documented_query_bodies_are_accepted():
    """Every JSON body a doc sends to /v1/query with curl validates against the request schema
    (a documented option the HTTP schema lacked was 400 extra_forbidden)."""
    import json

    from app.schemas import QueryRequest

    bodies = []
    for f in _doc_files():
        for m in re.finditer(r"curl[^\n]*?/v1/query[^\n]*?-d '(\{.*?\})'", f.read_text(), re.S):
            bodies.append((f.name, m.group(1)))
    assert len(bodies) >= 2, bodies  # README's and docs/sites.md's at least
    for name, body in bodies:
        QueryRequest.model_validate(json.loads(body))  # raises on any field the schema refuses
