"""Upload bodies that generated clients send (issue 28): each admin upload takes a
``multipart/form-data`` ``file`` part and the raw body documented as ``application/octet-stream``,
beside the media types curl users send (``application/gzip``, ``application/yaml``, ...)."""

from __future__ import annotations

import json

import yaml

from app.store import bundle_archive_bytes

SITE_FILE = "/v1/admin/sites/sim-tiny/site-file"


def _site_doc() -> dict:
    return {"format": "lamp-site/1", "site": "sim-tiny", "levels": {"L1": {"elevation": 0.0, "bundle": "L1"}}}


def test_upload_operations_document_generator_friendly_bodies(tiny_client):
    spec = tiny_client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    for path, method in (("/v1/admin/maps", "post"), ("/v1/admin/maps/{site_id}/{level_name}", "put"),
                         ("/v1/admin/sites/{site_id}/site-file", "put")):
        body = spec["paths"][path][method]["requestBody"]
        content = body["content"]
        assert "multipart/form-data" in content and "application/octet-stream" in content, (path, list(content))
        # Only media types a generator can build (json, multipart, octet-stream); the others are named.
        assert set(content) <= {"application/json", "multipart/form-data", "application/octet-stream"}, path
        upload = schemas[content["multipart/form-data"]["schema"]["$ref"].rsplit("/", 1)[1]]
        assert upload["required"] == ["file"] and upload["properties"]["file"]["format"] == "binary"
        assert "application/gzip" in body["description"] or "application/yaml" in body["description"], path


def test_archive_as_octet_stream(fresh_tiny_client, tiny_bundle, clone, auth, tmp_path):
    """The raw body a generated client sends (``File`` payload, ``application/octet-stream``)."""
    c = fresh_tiny_client
    src = clone(tiny_bundle, tmp_path / "up", meta={"site": "octet"})
    r = c.put("/v1/admin/maps/octet/L1", content=bundle_archive_bytes(src, "tar.gz"),
              headers={**auth, "content-type": "application/octet-stream"})
    assert r.status_code == 201, r.text
    assert r.json()["site_id"] == "octet" and r.json()["version"] == 1


def test_site_file_multipart_raw_and_json_agree(fresh_tiny_client, auth, problem):
    c = fresh_tiny_client
    text = yaml.safe_dump(_site_doc())
    raw = c.put(SITE_FILE, content=text.encode(), headers={**auth, "Content-Type": "application/yaml"})
    assert raw.status_code == 200, raw.text
    part = c.put(SITE_FILE, files={"file": ("site.yaml", text.encode(), "application/yaml")}, headers=auth)
    assert part.status_code == 200, part.text
    octet = c.put(SITE_FILE, content=text.encode(), headers={**auth, "Content-Type": "application/octet-stream"})
    as_json = c.put(SITE_FILE, content=json.dumps(_site_doc()).encode(),
                    headers={**auth, "Content-Type": "application/json"})
    versions = [r.json()["site_version"] for r in (raw, part, octet, as_json)]
    assert versions == [1, 2, 3, 4], [r.text for r in (octet, as_json)]
    assert part.json()["transitions"] == raw.json()["transitions"]


def test_site_file_multipart_errors(fresh_tiny_client, auth, problem):
    c = fresh_tiny_client
    p = problem(c.put(SITE_FILE, files={"other": ("x.yaml", b"a: 1", "application/yaml")}, headers=auth),
                400, "BAD_REQUEST")
    assert p["errors"] == [{"pointer": "/file", "detail": "missing"}]
    # The part's file name names the file in errors (as X-Filename does for a raw body).
    bad = yaml.safe_dump({**_site_doc(), "site": "elsewhere"}).encode()
    p = problem(c.put(SITE_FILE, files={"file": ("plant.yaml", bad, "application/yaml")}, headers=auth), 422,
                "BAD_SITE")
    assert "plant.yaml" in p["detail"], p["detail"]
    problem(c.put(SITE_FILE, content=b"x", headers={**auth, "Content-Type": "image/png"}), 415,
            "UNSUPPORTED_MEDIA_TYPE")
    problem(c.put(SITE_FILE, files={"file": ("big.yaml", b"#" * ((1 << 20) + 10), "application/yaml")},
                  headers=auth), 413, "PAYLOAD_TOO_LARGE")
