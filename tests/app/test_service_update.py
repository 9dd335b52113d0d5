"""Map updates through the service: POST /v1/admin/maps/{site}/{level}/updates with a capture archive
makes the level's next version (hot-swapped as imports are, lineage in GET); refused updates are 4xx
problems and the current version keeps serving."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def revisit(tmp_path_factory) -> Path:
    """A second drive of the tiny demo site (seed 0) after objects moved: its whole road grid again."""
    from lamp_core.sim.scenario import ScenarioConfig, write_scenario

    sc = write_scenario(tmp_path_factory.mktemp("revisit") / "sc", "tiny", 0,
                        scenario=ScenarioConfig(kind="change", revisit_fraction=1.0))
    return sc / "update"


def _archive(capture: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(capture, arcname="capture")
    return buf.getvalue()


def _edited(capture: Path, tmp: Path, **changes) -> Path:
    out = tmp / f"cap-{'-'.join(changes)}"
    shutil.copytree(capture, out)
    meta = json.loads((out / "capture.json").read_text())
    meta.update(changes)
    (out / "capture.json").write_text(json.dumps(meta))
    return out


def test_an_update_upload_makes_the_next_version_with_its_lineage(fresh_tiny_client, tiny_query, revisit, auth,
                                                                   problem, tmp_path):
    from lamp_core.update import capture_digest

    c = fresh_tiny_client
    site, level = tiny_query["site_id"], tiny_query["start"]["level_name"]
    url = f"/v1/admin/maps/{site}/{level}/updates"
    before = c.get(f"/v1/admin/maps/{site}/{level}", headers=auth).json()
    assert before["lineage"] is None
    headers = {**auth, "content-type": "application/gzip"}
    r = c.post(url + "?min_steps=20&epochs=1", content=_archive(revisit), headers=headers)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["version"] == before["version"] + 1 and body["loaded"]
    lin = body["lineage"]
    assert lin["parent"]["version"] == before["version"] and lin["parent"]["bundle_sha256"] == before["sha256"]
    assert lin["capture_sha256"] == capture_digest(revisit) and lin["updates"] == 1
    got = c.get(f"/v1/admin/maps/{site}/{level}", headers=auth).json()
    assert got["version"] == body["version"] and got["lineage"] == lin
    served = c.app.state.services.registry.get(site, level)
    assert served.version == body["version"] and served.map.meta["lineage"] == lin
    assert c.post("/v1/query", json=tiny_query).status_code == 200

    # Refused: each leaves the served version as it is.
    version = body["version"]
    cases = [(_edited(revisit, tmp_path, encoder="open_clip:ViT-B-32:laion2b_s34b_b79k"), "UPDATE_ENCODER_MISMATCH"),
             (_edited(revisit, tmp_path, frame_id="odom"), "UPDATE_FRAME_MISMATCH"),
             (_edited(revisit, tmp_path, level="L7"), "UPDATE_LEVEL_MISMATCH")]
    far = tmp_path / "far"
    shutil.copytree(revisit, far)
    rows = (far / "poses.csv").read_text().splitlines()
    head = rows[0].split(",")
    tx = head.index("tx")
    moved = [rows[0]] + [",".join(str(float(v) + 500.0) if i == tx else v for i, v in enumerate(line.split(",")))
                         for line in rows[1:]]
    (far / "poses.csv").write_text("\n".join(moved) + "\n")
    cases.append((far, "UPDATE_DRIVE_DISJOINT"))
    for cap, code in cases:
        detail = problem(c.post(url + "?min_steps=1&epochs=1", content=_archive(cap), headers=headers), 422, code)
        assert detail["detail"]
        assert c.app.state.services.registry.get(site, level).version == version
    bad = tmp_path / "bad"
    shutil.copytree(revisit, bad)
    np.save(bad / "embeddings.npy", np.zeros((3, 4), np.float32))
    problem(c.post(url, content=_archive(bad), headers=headers), 422, "BAD_CAPTURE")
    no_capture = io.BytesIO()
    with tarfile.open(fileobj=no_capture, mode="w:gz") as tf:
        data = b"hello"
        info = tarfile.TarInfo("readme.txt")
        info.size = len(data)
        tf.addfile(info, io.BytesIO(data))
    problem(c.post(url, content=no_capture.getvalue(), headers=headers), 422, "BAD_ARCHIVE")
    problem(c.post(f"/v1/admin/maps/{site}/L9/updates", content=_archive(revisit), headers=headers), 404,
            "UNKNOWN_MAP")
    problem(c.post(url, content=b"{}", headers={**auth, "content-type": "application/json"}), 415,
            "UNSUPPORTED_MEDIA_TYPE")
    problem(c.post(url + "?epochs=0", content=_archive(revisit), headers=headers), 400, "BAD_REQUEST")
    assert c.post(url, content=_archive(revisit), headers={"content-type": "application/gzip"}).status_code == 401
    assert c.app.state.services.registry.get(site, level).version == version
