"""Floor plans through the service: the demo's simulated Nav2 map is served with the level,
an operator stores another one with PUT /v1/admin/maps/{site}/{level}/floorplan; /readyz and
the viewer backend report the demo build's stage and progress."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

YAML = b"image: whatever.pgm\nresolution: 0.25\norigin: [-2.0, -3.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


def _pgm(h=40, w=60) -> bytes:
    img = np.full((h, w), 254, np.uint8)
    img[:5, :5] = 0  # top-left: occupied
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PPM")
    return buf.getvalue()


def _served(client, site, level):
    return client.app.state.services.registry.get(site, level)


def test_demo_level_is_served_with_the_simulators_floor_plan(fresh_tiny_client, tiny_query):
    site, level = tiny_query["site_id"], tiny_query["start"]["level_name"]
    plan = _served(fresh_tiny_client, site, level).map.floorplan
    assert plan is not None and plan.resolution == 0.5
    assert plan.free_mask().any() and plan.occupied_mask().any()


def test_admin_stores_a_nav2_map_with_the_level(fresh_tiny_client, tiny_query, auth, problem):
    c = fresh_tiny_client
    site, level = tiny_query["site_id"], tiny_query["start"]["level_name"]
    url = f"/v1/admin/maps/{site}/{level}/floorplan"
    before = _served(c, site, level).version
    files = {"yaml": ("map.yaml", YAML, "application/x-yaml"), "image": ("map.pgm", _pgm(), "image/x-portable-graymap")}
    r = c.put(url, files=files, headers=auth)
    assert r.status_code == 200, r.text
    assert r.json()["version"] == before + 1
    plan = _served(c, site, level).map.floorplan
    assert plan.shape == (40, 60) and plan.origin == (-2.0, -3.0, 0.0)
    assert plan.grid[39, 0] == 100 and plan.grid[0, 0] == 0  # Nav2's y-flip: the image top is the far edge
    # Queries still work on the new version.
    assert c.post("/v1/query", json=tiny_query).status_code == 200
    # Errors name what is wrong; never a 500.
    problem(c.put(url, files={"yaml": files["yaml"]}, headers=auth), 400, "BAD_REQUEST")
    bad = {"yaml": ("map.yaml", b"image: x.pgm\norigin: [0, 0, 0]\n", "text/plain"), "image": files["image"]}
    assert "resolution" in problem(c.put(url, files=bad, headers=auth), 422, "BAD_FLOORPLAN")["detail"]
    binary_yaml = {"yaml": ("map.yaml", _pgm(), "image/png"), "image": files["image"]}
    assert "UTF-8" in problem(c.put(url, files=binary_yaml, headers=auth), 422, "BAD_FLOORPLAN")["detail"]
    junk = {"yaml": files["yaml"], "image": ("map.pgm", b"not an image", "application/octet-stream")}
    problem(c.put(url, files=junk, headers=auth), 422, "BAD_FLOORPLAN")
    problem(c.put(f"/v1/admin/maps/{site}/L9/floorplan", files=files, headers=auth), 404, "UNKNOWN_MAP")
    problem(c.put(url, content=YAML, headers={**auth, "content-type": "application/x-yaml"}), 415,
            "UNSUPPORTED_MEDIA_TYPE")
    assert c.put(url, files=files).status_code == 401


def test_readyz_reports_the_demo_build_stage_and_progress(make_settings, problem):
    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(make_settings())
    with TestClient(app, raise_server_exceptions=False) as c:
        services = app.state.services
        services.readiness.wait(30)
        services.readiness.set("building_demo", "building the simulated 'small' demo site")
        services.readiness.set_progress("building L1: training", 0.42)
        body = problem(c.get("/readyz"), 503, "NOT_READY")
        assert body["state"] == "building_demo" and body["stage"] == "building L1: training"
        assert body["progress"] == pytest.approx(0.42)
        assert services.backend.progress() == {"state": "building_demo", "detail": body["detail"].split(": ", 1)[1],
                                               "stage": "building L1: training", "progress": 0.42}
        services.readiness.set("ready", "ok")
        assert c.get("/readyz").status_code == 200 and services.backend.progress()["progress"] is None


@pytest.mark.slow
def test_demo_build_reports_stages_with_a_rising_fraction(tmp_path):
    from app.demo import build_demo

    seen = []
    demo = build_demo(tmp_path, "tiny", 0, on_stage=lambda stage, f: seen.append((stage, f)))
    assert demo.bundles and seen[0] == ("simulating the site", 0.0) and seen[-1][1] == pytest.approx(1.0)
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions)
    assert any("training" in s for s, _ in seen) and len({round(f, 2) for f in fractions}) > 5


def test_viewer_live_keep_setting(make_settings):
    from app.settings import SettingsError, load_settings

    assert make_settings().viewer_live_keep == 50
    assert load_settings(viewer_live_keep=7, viewer=False).viewer_live_keep == 7
    with pytest.raises(SettingsError, match="LAMP_VIEWER_LIVE_KEEP=0"):
        load_settings(viewer_live_keep=0)
