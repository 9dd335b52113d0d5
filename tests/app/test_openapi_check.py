"""scripts/openapi.py: the breaking-change check on hand-made document pairs, and the version rule."""

from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("openapi_script", ROOT / "scripts" / "openapi.py")
openapi = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(openapi)


def _doc() -> dict:
    """A small API: a query with a request model (a oneOf goal, an enum option) and a response."""
    ref = "#/components/schemas/"
    return {
        "openapi": "3.1.0", "info": {"title": "t", "version": "0.1.0"},
        "paths": {
            "/v1/query": {"post": {
                "requestBody": {"required": True, "content": {"application/json": {"schema": {"$ref": ref + "Req"}}}},
                "responses": {"200": {"description": "ok", "content": {
                    "application/json": {"schema": {"$ref": ref + "Answer"}}}}}}},
            "/v1/sites": {"get": {
                "parameters": [{"name": "limit", "in": "query", "required": False, "schema": {"type": "integer"}}],
                "responses": {"200": {"description": "ok", "content": {
                    "application/json": {"schema": {"type": "array", "items": {"$ref": ref + "Site"}}}}}}},
                "delete": {"responses": {"204": {"description": "gone"}}}},
        },
        "components": {"schemas": {
            "Req": {"type": "object", "additionalProperties": False, "required": ["goal"], "properties": {
                "goal": {"oneOf": [{"$ref": ref + "TextGoal"}, {"$ref": ref + "EmbeddingGoal"}]},
                "client_id": {"anyOf": [{"type": "string"}, {"type": "null"}]},
                "detail": {"type": "string", "enum": ["lean", "full"]}}},
            "TextGoal": {"type": "object", "required": ["text"], "properties": {"text": {"type": "string"}}},
            "EmbeddingGoal": {"type": "object", "required": ["embedding"],
                              "properties": {"embedding": {"type": "array", "items": {"type": "number"}}}},
            "Answer": {"type": "object", "required": ["found", "goal", "path"], "properties": {
                "found": {"type": "boolean"}, "goal": {"$ref": ref + "Pose"}, "frame_id": {"const": "map"},
                "path": {"type": "array", "items": {"$ref": ref + "Pose"}},
                "kind": {"type": "string", "enum": ["lift", "stairs"]}}},
            "Pose": {"type": "object", "required": ["x", "y"], "properties": {
                "x": {"type": "number"}, "y": {"type": "number"}, "yaw": {"type": "number"}}},
            "Site": {"type": "object", "required": ["site_id"], "properties": {"site_id": {"type": "string"}}},
        }},
    }


def _changed(edit) -> list[str]:
    old, new = _doc(), _doc()
    edit(new)
    return openapi.breaking_changes(old, new)


def _schemas(d: dict) -> dict:
    return d["components"]["schemas"]


def test_identical_documents_have_no_breaking_change():
    assert openapi.breaking_changes(_doc(), _doc()) == []


def test_additions_that_clients_do_not_rely_on_pass():
    def widen(d):
        s = _schemas(d)
        s["Answer"]["properties"]["extra"] = {"type": "string"}           # new optional response field
        s["Answer"]["properties"]["kind"]["enum"].append("ramp")          # new enum value
        s["Req"]["properties"]["top_k"] = {"type": "integer"}             # new optional request field
        s["Req"]["properties"]["goal"]["oneOf"].append({"$ref": "#/components/schemas/ImageGoal"})
        s["ImageGoal"] = {"type": "object", "required": ["image"], "properties": {"image": {"type": "string"}}}
        s["Answer"]["required"].append("kind")                            # a response field now always sent
        d["paths"]["/v1/new"] = {"get": {"responses": {"200": {"description": "ok"}}}}
        d["paths"]["/v1/sites"]["get"]["parameters"].append(
            {"name": "offset", "in": "query", "required": False, "schema": {"type": "integer"}})

    assert _changed(widen) == []


@pytest.mark.parametrize("edit,expected", [
    (lambda d: d["paths"].pop("/v1/sites"), "/v1/sites: path removed"),
    (lambda d: d["paths"]["/v1/sites"].pop("delete"), "DELETE /v1/sites: operation removed"),
    (lambda d: _schemas(d)["Answer"]["required"].remove("path"),
     "POST /v1/query 200.path: response field no longer required"),
    (lambda d: (_schemas(d)["Answer"]["required"].remove("path"), _schemas(d)["Answer"]["properties"].pop("path")),
     "POST /v1/query 200.path: required response field removed"),
    (lambda d: _schemas(d)["Pose"]["required"].remove("y"),
     "POST /v1/query 200.goal.y: response field no longer required"),
    (lambda d: _schemas(d)["Answer"]["properties"].update(goal={"anyOf": [
        {"$ref": "#/components/schemas/Pose"}, {"type": "null"}]}),
     "POST /v1/query 200.goal: required response field may now be null"),
    (lambda d: _schemas(d)["Answer"]["properties"]["kind"]["enum"].remove("stairs"),
     "POST /v1/query 200.kind: enum value 'stairs' removed"),
    (lambda d: _schemas(d)["Answer"]["properties"]["frame_id"].update(const="odom"),
     "POST /v1/query 200.frame_id: constant 'map' is now 'odom'"),
    (lambda d: _schemas(d)["Req"]["properties"]["detail"]["enum"].remove("full"),
     "POST /v1/query body.detail: enum value 'full' removed"),
    (lambda d: _schemas(d)["Req"]["required"].append("client_id"),
     "POST /v1/query body.client_id: new required request field"),
    (lambda d: _schemas(d)["Req"]["properties"].pop("client_id"),
     "POST /v1/query body.client_id: request field no longer accepted"),
    (lambda d: _schemas(d)["Req"]["properties"]["goal"]["oneOf"].pop(1),
     "POST /v1/query body.goal: the EmbeddingGoal form of this value is no longer accepted"),
    (lambda d: _schemas(d)["TextGoal"].update(required=["text", "lang"]),
     "POST /v1/query body.goal|TextGoal.lang: new required request field"),
    (lambda d: d["paths"]["/v1/sites"]["get"]["parameters"][0].update(required=True),
     "GET /v1/sites: new required query parameter 'limit'"),
    (lambda d: d["paths"]["/v1/query"]["post"]["requestBody"]["content"].update(
        {"multipart/form-data": d["paths"]["/v1/query"]["post"]["requestBody"]["content"].pop("application/json")}),
     "POST /v1/query: request media type application/json removed"),
    (lambda d: d["paths"]["/v1/sites"]["get"]["responses"].update({"201": d["paths"]["/v1/sites"]["get"][
        "responses"].pop("200")}), "GET /v1/sites: response 200 removed"),
    (lambda d: _schemas(d)["Site"]["required"].clear(), "GET /v1/sites 200[].site_id: response field no longer "
                                                        "required"),
])
def test_each_narrowing_is_reported(edit, expected):
    assert _changed(edit) == [expected]


def test_recursive_schemas_terminate():
    def recursive(d):
        _schemas(d)["Pose"]["properties"]["parent"] = {"$ref": "#/components/schemas/Pose"}

    old, new = _doc(), _doc()
    recursive(old)
    recursive(new)
    _schemas(new)["Pose"]["required"] = ["x"]
    assert openapi.breaking_changes(old, new) == ["POST /v1/query 200.goal.y: response field no longer required"]


@pytest.mark.parametrize("old,new,bump", [("0.1.0", "0.2.0", True), ("0.1.3", "0.1.4", False),
                                          ("1.4.0", "2.0.0", True), ("1.4.0", "1.5.0", False),
                                          ("0.2.0", "0.2.0", False), ("0.9.1", "1.0.0", True)])
def test_breaking_version_bump(old, new, bump):
    assert openapi.breaking_bump(old, new) is bump


def test_cli_diff_on_files(tmp_path, capsys):
    old, new = _doc(), _doc()
    new["paths"].pop("/v1/sites")
    (tmp_path / "old.json").write_text(json.dumps(old))
    (tmp_path / "new.json").write_text(json.dumps(new))
    assert openapi.main(["diff", str(tmp_path / "old.json"), str(tmp_path / "new.json")]) == 1
    assert "/v1/sites: path removed" in capsys.readouterr().out
    assert openapi.main(["diff", str(tmp_path / "old.json"), str(tmp_path / "old.json")]) == 0


def test_the_served_document_is_valid_openapi():
    pytest.importorskip("openapi_spec_validator")
    doc = openapi.served_document()
    assert openapi.validation_problem(copy.deepcopy(doc)) is None
    assert openapi.validation_problem({**doc, "paths": {"/x": {"get": {"responses": {"200": 5}}}}})


def _repo(tmp_path, monkeypatch, version: str):
    """A git repository with pyproject.toml at ``version``, docs/openapi.json committed as _doc()."""
    import subprocess

    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    git("init", "-q")
    (tmp_path / "docs").mkdir()
    (tmp_path / "pyproject.toml").write_text(f'[project]\nname = "x"\nversion = "{version}"\n')
    (tmp_path / "docs" / "openapi.json").write_text(openapi.dumps(_doc()))
    git("add", ".")
    git("commit", "-q", "-m", "v1")
    monkeypatch.setattr(openapi, "ROOT", tmp_path)
    monkeypatch.setattr(openapi, "DOC", tmp_path / "docs" / "openapi.json")
    monkeypatch.setattr(openapi, "validation_problem", lambda doc: None)
    return git


def test_check_against_the_previous_committed_version(tmp_path, monkeypatch, capsys):
    git = _repo(tmp_path, monkeypatch, "0.1.0")
    served = _doc()
    monkeypatch.setattr(openapi, "served_document", lambda: served)
    assert openapi.check(None) == 0  # current, and no earlier version to compare with
    served["paths"].pop("/v1/sites")
    assert openapi.check(None) == 1 and "differs from the served document" in capsys.readouterr().err
    openapi.main(["write"])
    assert openapi.check(None) == 1  # written, not committed: still a removed path against HEAD
    assert "/v1/sites: path removed" in capsys.readouterr().out
    git("commit", "-qam", "v2")
    assert openapi.check(None) == 1  # committed: the previous version is the base
    assert openapi.check("HEAD") == 0  # or the base named
    capsys.readouterr()


def test_a_breaking_version_bump_announces_the_change(tmp_path, monkeypatch, capsys):
    git = _repo(tmp_path, monkeypatch, "0.1.0")
    served = _doc()
    served["paths"].pop("/v1/sites")
    served["info"]["version"] = "0.2.0"
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "x"\nversion = "0.2.0"\n')
    monkeypatch.setattr(openapi, "served_document", lambda: served)
    openapi.main(["write"])
    git("commit", "-qam", "v2")
    capsys.readouterr()
    assert openapi.check(None) == 0
    out = capsys.readouterr().out
    assert "breaking: /v1/sites: path removed" in out and "announced by version 0.1.0 -> 0.2.0" in out


def test_check_wants_the_installed_version_to_be_pyprojects(tmp_path, monkeypatch, capsys):
    _repo(tmp_path, monkeypatch, "0.3.0")
    monkeypatch.setattr(openapi, "served_document", _doc)
    assert openapi.check(None) == 1 and "pip install -e ." in capsys.readouterr().err
