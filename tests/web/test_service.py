"""End to end with the real service: the viewer started by the app on the simulated tiny
demo site, queried through ``app.viewer_backend.ServiceViewerBackend``; a ``POST /v1/query``
shows up in live mode. Builds the tiny site (simulation + field training): slow."""

from __future__ import annotations

import socket
import time
import urllib.request

import numpy as np
import pytest

from web import colors as C
from web.convert import path_points, pose_of, xyzw_to_wxyz

pytestmark = pytest.mark.slow
TOL = 1e-3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    pytest.importorskip("app.main", reason="the service (app/) is not available")
    pytest.importorskip("lamp_core.sim", reason="lamp_core.sim is not available")
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import load_settings

    settings = load_settings(data_dir=tmp_path_factory.mktemp("viewer-data"), demo_preset="tiny",
                             viewer=True, viewer_port=_free_port(), host="127.0.0.1", admin_keys="k" * 24)
    app = create_app(settings)
    with TestClient(app, raise_server_exceptions=False) as client:
        services = app.state.services
        assert services.readiness.wait(240), services.readiness.detail
        end = time.monotonic() + 30
        while services.viewer is None and services.viewer_error is None and time.monotonic() < end:
            time.sleep(0.05)
        assert services.viewer is not None, services.viewer_error
        yield client, services


def test_viewer_runs_beside_the_service(served):
    client, services = served
    v = services.viewer
    assert v.url.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(v.url, timeout=10) as r:
        assert r.status == 200 and "<title>Viser</title>" in r.read().decode()
    site = services.demo_example["site_id"]
    assert v.site_id == site and "nodes" in v.drawn
    m = services.backend.get_map(v.site_id, v.level)
    np.testing.assert_allclose(v.to_world(np.asarray(v.handle("nodes").points, np.float64)),
                               m.graph.poses[:, :3], atol=TOL)
    assert "Simulated site" in v.gui["map_info"].content


def test_viewer_query_through_the_service(served):
    _, services = served
    v = services.viewer
    text = services.demo_example["goal"]["text"]
    resp = v.run_query(text)
    sims = np.asarray(resp["node_scores"])
    assert len(sims) == len(v.handle("nodes").points)
    green = np.asarray(v.handle("nodes").colors)[np.argsort(sims), 1].astype(int)
    assert np.all(np.diff(green) >= 0)
    goal = pose_of(resp["goal"])
    g = v.handle("goal")
    np.testing.assert_allclose(v.to_world(np.asarray(g.position)), goal[:3], atol=TOL)
    np.testing.assert_allclose(np.asarray(g.wxyz), xyzw_to_wxyz(goal[3:]), atol=1e-6)
    coarse, _ = path_points(resp)
    if len(coarse) > 1:
        np.testing.assert_allclose(v.to_world(np.asarray(v.handle("coarse_path").points, np.float64))[:, 0],
                                   coarse[:-1], atol=TOL)
    # The service's heatmap (LampMap.similarity_grid) drawn at the cell size it used.
    hm = v.heatmap
    img = np.asarray(v.handle("heatmap").image)
    up = img.shape[0] // hm["sims"].shape[0]
    assert img.shape[:2] == (hm["sims"].shape[0] * up, hm["sims"].shape[1] * up)
    lo, hi = v.color_range
    np.testing.assert_array_equal(img[::up, ::up, :3], C.viridis(hm["sims"], lo, hi))
    assert "κ" in v.gui["result"].content


def test_post_query_appears_live(served):
    client, services = served
    v = services.viewer
    assert v.live
    example = dict(services.demo_example)
    r = client.post("/v1/query", json=example)
    assert r.status_code == 200, r.text
    resp = r.json()
    services.engine.feed.flush(10)
    assert v.wait_live(10)
    entry = v.live_queries[0]
    assert entry["query_id"] == resp["query_id"]
    goal = pose_of(resp["goal"])
    np.testing.assert_allclose(v.to_world(np.asarray(v.handle("live/0/goal").position)), goal[:3], atol=TOL)
    # The viewer's own queries never show up as live ones.
    n = len(v.live_queries)
    v.run_query(example["goal"]["text"])
    services.engine.feed.flush(10)
    assert v.wait_live(10) and len(v.live_queries) == n
