"""Admin map import / replace / delete, safe archive extraction, bundle checks."""

from __future__ import annotations

import io
import json
import tarfile
import zipfile

import numpy as np
import pytest

from app.store import bundle_archive_bytes


def _query(site: str) -> dict:
    return {"site_id": site, "goal": {"text": "a bench"},
            "start": {"level_name": "L1", "position": {"x": 20.0, "y": 8.0, "z": 1.2}, "yaw": 0.0}}


def _data(client):
    return client.app.state.services.settings.resolved_data_dir


def test_import_replace_delete_cycle(fresh_tiny_client, tiny_bundle, clone, auth, problem):
    c = fresh_tiny_client
    clone(tiny_bundle, _data(c) / "incoming" / "b", meta={"site": "lab"})
    r = c.post("/v1/admin/maps", json={"path": "incoming/b"}, headers=auth)
    assert r.status_code == 201, r.text
    m = r.json()
    assert m["site_id"] == "lab" and m["level_name"] == "L1" and m["version"] == 1 and m["loaded"]
    assert r.headers["location"] == "/v1/admin/maps/lab/L1"
    # The bundle was copied into managed storage.
    assert m["bundle_path"].startswith(str(_data(c) / "maps" / "lab" / "L1"))
    assert c.post("/v1/query", json=_query("lab")).json()["map_version"] == 1
    assert {s["site_id"] for s in c.get("/v1/sites").json()["data"]} == {"sim-tiny", "lab"}

    problem(c.post("/v1/admin/maps", json={"path": "incoming/b"}, headers=auth), 409, "MAP_EXISTS")

    r = c.put("/v1/admin/maps/lab/L1", json={"path": "incoming/b"}, headers=auth)
    assert r.status_code == 200 and r.json()["version"] == 2
    assert c.post("/v1/query", json=_query("lab")).json()["map_version"] == 2
    assert c.get("/v1/sites/lab").json()["levels"][0]["bundle_version"] == 2
    listed = c.get("/v1/admin/maps", headers=auth).json()
    assert listed["count"] == 2 and {x["site_id"] for x in listed["data"]} == {"sim-tiny", "lab"}
    assert c.get("/v1/admin/maps/lab/L1", headers=auth).json()["version"] == 2
    problem(c.get("/v1/admin/maps/lab/L7", headers=auth), 404, "UNKNOWN_MAP")

    # PUT of a bundle for another site/level is refused.
    p = problem(c.put("/v1/admin/maps/other/L1", json={"path": "incoming/b"}, headers=auth), 422, "BAD_BUNDLE")
    assert "lab/L1" in p["detail"]

    assert c.delete("/v1/admin/maps/lab/L1", headers=auth).status_code == 204
    problem(c.post("/v1/query", json=_query("lab")), 404, "UNKNOWN_SITE")
    problem(c.get("/v1/sites/lab"), 404, "UNKNOWN_SITE")
    problem(c.delete("/v1/admin/maps/lab/L1", headers=auth), 404, "UNKNOWN_MAP")
    assert not (_data(c) / "maps" / "lab" / "L1").exists()
    text = c.get("/metrics").text
    assert "lamp_maps_loaded 1.0" in text


def test_put_creates_and_version_dirs_pruned(fresh_tiny_client, tiny_bundle, clone, auth):
    c = fresh_tiny_client
    clone(tiny_bundle, _data(c) / "b", meta={"site": "depot"})
    r = c.put("/v1/admin/maps/depot/L1", json={"path": "b"}, headers=auth)
    assert r.status_code == 201 and r.json()["version"] == 1
    for v in (2, 3):
        assert c.put("/v1/admin/maps/depot/L1", json={"path": "b"}, headers=auth).json()["version"] == v
    kept = sorted(p.name for p in (_data(c) / "maps" / "depot" / "L1").iterdir() if not p.name.startswith("."))
    assert kept == ["v2", "v3"]  # the previous version stays for queries in flight


@pytest.mark.parametrize("fmt,multipart", [("tar.gz", False), ("zip", True), ("zip", False), ("tar.gz", True)])
def test_upload_archive(fresh_tiny_client, tiny_bundle, clone, auth, tmp_path, fmt, multipart):
    c = fresh_tiny_client
    src = clone(tiny_bundle, tmp_path / "up", meta={"site": "uploaded"})
    data = bundle_archive_bytes(src, fmt)
    if multipart:
        r = c.post("/v1/admin/maps", files={"file": (f"b.{fmt}", data, "application/octet-stream")}, headers=auth)
    else:
        ctype = "application/zip" if fmt == "zip" else "application/gzip"
        r = c.post("/v1/admin/maps", content=data, headers={**auth, "content-type": ctype})
    assert r.status_code == 201, r.text
    assert c.post("/v1/query", json=_query("uploaded")).status_code == 200
    assert not any((_data(c) / "tmp").iterdir())  # upload scratch removed


def _tar(members) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, kind, payload in members:
            info = tarfile.TarInfo(name)
            if kind == "file":
                info.size = len(payload)
                tar.addfile(info, io.BytesIO(payload))
            elif kind == "symlink":
                info.type = tarfile.SYMTYPE
                info.linkname = payload
                tar.addfile(info)
            elif kind == "hardlink":
                info.type = tarfile.LNKTYPE
                info.linkname = payload
                tar.addfile(info)
    return buf.getvalue()


def _zip(members) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, kind, payload in members:
            zi = zipfile.ZipInfo(name)
            if kind == "symlink":
                zi.external_attr = (0o120777 << 16)
                zf.writestr(zi, payload)
            else:
                zf.writestr(zi, payload)
    return buf.getvalue()


@pytest.mark.parametrize("archive", [
    _tar([("../evil.txt", "file", b"x")]),
    _tar([("/tmp/evil-abs.txt", "file", b"x")]),
    _tar([("b/bundle.json", "symlink", "/etc/passwd")]),
    _tar([("b/link", "hardlink", "/etc/passwd")]),
    _tar([("b/a.txt", "file", b"x")]),  # no bundle.json
    _zip([("../../evil.txt", "file", "x")]),
    _zip([("b/bundle.json", "symlink", "/etc/passwd")]),
])
def test_unsafe_archives_refused(fresh_tiny_client, auth, problem, tmp_path, archive):
    c = fresh_tiny_client
    ctype = "application/zip" if archive[:2] == b"PK" else "application/gzip"
    problem(c.post("/v1/admin/maps", content=archive, headers={**auth, "content-type": ctype}), 422, "BAD_ARCHIVE")
    data = _data(c)
    assert not (data.parent / "evil.txt").exists() and not (data / "evil.txt").exists()
    assert not list(data.rglob("evil*"))
    assert not any((data / "tmp").iterdir())


def test_bad_bundles_refused(fresh_tiny_client, tiny_bundle, clone, auth, problem):
    c = fresh_tiny_client
    d = _data(c)
    bad = clone(tiny_bundle, d / "corrupt", meta={"site": "corrupt"})
    with open(bad / "field.safetensors", "r+b") as fh:  # flip bytes: sha256 no longer matches
        fh.seek(100)
        fh.write(b"\x00\x01\x02\x03")
    p = problem(c.post("/v1/admin/maps", json={"path": "corrupt"}, headers=auth), 422, "BAD_BUNDLE")
    assert "sha256" in p["detail"]
    clone(tiny_bundle, d / "badname", meta={"site": "../../etc"})
    problem(c.post("/v1/admin/maps", json={"path": "badname"}, headers=auth), 422, "BAD_BUNDLE")
    (d / "notabundle").mkdir()
    problem(c.post("/v1/admin/maps", json={"path": "notabundle"}, headers=auth), 422, "BAD_BUNDLE")
    # A bundle file that is a link is refused.
    linked = clone(tiny_bundle, d / "linked", meta={"site": "linked"})
    (linked / "graph.npz").unlink()
    (linked / "graph.npz").symlink_to(tiny_bundle / "graph.npz")
    problem(c.post("/v1/admin/maps", json={"path": "linked"}, headers=auth), 422, "BAD_BUNDLE")
    problem(c.post("/v1/admin/maps", json={"pth": "x"}, headers=auth), 400, "BAD_REQUEST")
    problem(c.post("/v1/admin/maps", content=b"{", headers={**auth, "content-type": "application/json"}),
            400, "BAD_REQUEST")
    assert {s["site_id"] for s in c.get("/v1/sites").json()["data"]} == {"sim-tiny"}


def test_random_weights_refused_unless_allowed(fresh_tiny_client, tiny_bundle, clone, auth, problem, tiny_cache,
                                               tmp_path, served_app):
    c = fresh_tiny_client
    clone(tiny_bundle, _data(c) / "rw", meta={"site": "rw", "random_weights": True})
    p = problem(c.post("/v1/admin/maps", json={"path": "rw"}, headers=auth), 422, "RANDOM_WEIGHTS_REFUSED")
    assert "LAMP_ALLOW_RANDOM_WEIGHTS" in p["detail"]

    data = tmp_path / "allowed"
    clone(tiny_bundle, data / "rw", meta={"site": "rw", "random_weights": True})
    client = served_app(tiny_cache, data, allow_random_weights=True)
    try:
        assert client.post("/v1/admin/maps", json={"path": "rw"}, headers=auth).status_code == 201
    finally:
        client.__exit__(None, None, None)


def test_upload_too_large(make_settings, problem, auth, tiny_bundle):
    from fastapi.testclient import TestClient

    from app.main import create_app

    data = bundle_archive_bytes(tiny_bundle)
    with TestClient(create_app(make_settings(max_upload_bytes=4096)), raise_server_exceptions=False) as c:
        problem(c.post("/v1/admin/maps", content=data, headers={**auth, "content-type": "application/gzip"}),
                413, "PAYLOAD_TOO_LARGE")


class _FakeImageEncoder:
    """A deterministic 384-d encoder with an image tower (stands in for open_clip)."""

    id = "fakeimg:test"
    dim = 384

    def embed_text(self, texts):
        from lamp_core.encoders import get_encoder, normalize_rows

        return normalize_rows(get_encoder("sentence-transformers:all-MiniLM-L6-v2").embed_text(list(texts)))

    def embed_images(self, images):
        from lamp_core.encoders import normalize_rows

        out = []
        for im in images:
            a = np.asarray(im.resize((8, 16)), dtype=np.float32).reshape(-1)  # [384]
            out.append(a - a.mean() + 1e-3)
        return normalize_rows(np.stack(out))


def test_image_goal_on_image_encoder(fresh_tiny_client, tiny_bundle, clone, auth, problem):
    import base64

    from PIL import Image

    from lamp_core.encoders import register_encoder_family

    register_encoder_family("fakeimg", lambda enc_id, device: _FakeImageEncoder())
    c = fresh_tiny_client
    clone(tiny_bundle, _data(c) / "img", meta={"site": "imgsite", "encoder": "fakeimg:test"})
    assert c.post("/v1/admin/maps", json={"path": "img"}, headers=auth).status_code == 201
    buf = io.BytesIO()
    Image.fromarray((np.random.default_rng(0).random((32, 32, 3)) * 255).astype(np.uint8)).save(buf, "PNG")
    body = {**_query("imgsite"), "goal": {"image": base64.b64encode(buf.getvalue()).decode()}}
    r = c.post("/v1/query", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["encoder"] == "fakeimg:test" and r.json()["timing_ms"]["text_embed"] == 0.0
    problem(c.post("/v1/query", json={**body, "goal": {"image": "!!notbase64!!"}}), 422, "BAD_GOAL")
    problem(c.post("/v1/query", json={**body, "goal": {"image": base64.b64encode(b"not an image").decode()}}),
            422, "BAD_GOAL")


def test_encoder_unavailable(fresh_tiny_client, tiny_bundle, clone, auth, problem):
    c = fresh_tiny_client
    clone(tiny_bundle, _data(c) / "noenc", meta={"site": "noenc", "encoder": "nosuchfamily:model"})
    assert c.post("/v1/admin/maps", json={"path": "noenc"}, headers=auth).status_code == 201
    r = c.post("/v1/query", json=_query("noenc"))
    problem(r, 503, "ENCODER_UNAVAILABLE")
    assert "retry-after" in r.headers
    # Embedding goals still work on that map.
    z = np.ones(384) / np.sqrt(384)
    assert c.post("/v1/query", json={**_query("noenc"), "goal": {"embedding": z.tolist()}}).status_code == 200


def test_restart_reloads_from_database(tiny_cache, tmp_path, tiny_bundle, clone, auth, served_app):
    """A second start on the same data dir serves the imported maps without rebuilding."""
    data = tmp_path / "d"
    clone(tiny_bundle, data / "x", meta={"site": "kept"})
    c1 = served_app(tiny_cache, data)
    try:
        assert c1.post("/v1/admin/maps", json={"path": "x"}, headers=auth).status_code == 201
    finally:
        c1.__exit__(None, None, None)
    c2 = served_app(tiny_cache, data)
    try:
        sites = {x["site_id"]: x for x in c2.get("/v1/sites").json()["data"]}
        assert set(sites) == {"sim-tiny", "kept"}
        assert all(lv["loaded"] for x in sites.values() for lv in x["levels"])
        assert c2.post("/v1/query", json=_query("kept")).status_code == 200
        assert json.loads((data / "demo" / "tiny-seed0" / "demo.json").read_text())["site_id"] == "sim-tiny"
    finally:
        c2.__exit__(None, None, None)


def test_broken_bundle_on_restart(tiny_cache, tmp_path, tiny_bundle, clone, auth, served_app, problem):
    """A stored bundle that no longer loads is reported (readyz, sites, MAP_UNAVAILABLE) and can be
    re-imported; the other maps keep serving."""
    data = tmp_path / "d"
    clone(tiny_bundle, data / "x", meta={"site": "fragile"})
    c1 = served_app(tiny_cache, data)
    try:
        stored = c1.post("/v1/admin/maps", json={"path": "x"}, headers=auth).json()["bundle_path"]
    finally:
        c1.__exit__(None, None, None)
    with open(f"{stored}/graph.npz", "r+b") as fh:
        fh.seek(64)
        fh.write(b"garbage!")
    # The database's copy is damaged too (else the replica re-fetches it from there and heals).
    import hashlib
    import sqlite3

    raw = open(f"{stored}/bundle.json", "rb").read()
    with sqlite3.connect(data / "lamp.db") as db:
        assert db.execute("UPDATE blobs SET data = ? WHERE sha256 = ?",
                          (raw.replace(b"fragile", b"fragilX"), hashlib.sha256(raw).hexdigest())).rowcount == 1
    c2 = served_app(tiny_cache, data)
    try:
        ready = c2.get("/readyz").json()
        assert len(ready["load_failures"]) == 1 and "fragile/L1" in ready["load_failures"][0]
        lv = c2.get("/v1/sites/fragile").json()["levels"][0]
        assert lv["loaded"] is False
        p = problem(c2.post("/v1/query", json=_query("fragile")), 503, "MAP_UNAVAILABLE")
        assert "re-import" in p["detail"]
        q = _query("fragile")
        q["start"].pop("level_name")
        problem(c2.post("/v1/query", json=q), 503, "MAP_UNAVAILABLE")
        assert c2.post("/v1/query", json=_query("sim-tiny")).status_code == 200
        assert c2.put("/v1/admin/maps/fragile/L1", json={"path": "x"}, headers=auth).json()["version"] == 2
        assert c2.post("/v1/query", json=_query("fragile")).status_code == 200
    finally:
        c2.__exit__(None, None, None)
