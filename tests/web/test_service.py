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
from web.convert import camera_pose_of, path_points, xyzw_to_wxyz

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


@pytest.fixture
def session(served):
    from web_fakes import HeadlessClient

    v = served[1].viewer
    before = set(v.sessions)
    c = HeadlessClient(v.url)
    end = time.monotonic() + 20
    while not (set(v.sessions) - before) and time.monotonic() < end:
        time.sleep(0.02)
    s = v.sessions[(set(v.sessions) - before).pop()]
    assert s.ready.wait(20)
    yield s
    c.close()


def test_viewer_runs_beside_the_service_with_the_floor_plan(served, session):
    client, services = served
    v, s = services.viewer, session
    assert v.url.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(v.url, timeout=10) as r:
        assert r.status == 200 and "<title>Viser</title>" in r.read().decode()
    assert s.site_id == services.demo_example["site_id"] and s.layers.level.nodes is not None
    m = services.backend.get_map(s.site_id, s.level)
    np.testing.assert_allclose(s.frame.to_world(np.asarray(s.layers.level.nodes.points, np.float64)),
                               m.graph.poses[:, :3], atol=TOL)
    assert "Simulated site" in s.map_panel.info.content
    # The simulator's Nav2 map is the level's floor plan, drawn as the ground plane.
    assert m.floorplan is not None and s.layers.floor.kind == "floor plan"
    assert s.layers.floor.plane.render_width == pytest.approx(m.floorplan.size_m[0])
    assert services.backend.progress()["state"] == "ready"


def test_viewer_query_through_the_service(served, session):
    _, services = served
    s = session
    text = services.demo_example["goal"]["text"]
    resp = s.run_query(text)
    sims = np.asarray(resp["node_scores"])
    assert len(sims) == len(s.layers.level.nodes.points)
    green = np.asarray(s.layers.level.nodes.colors)[np.argsort(sims), 1].astype(int)
    assert np.all(np.diff(green) >= 0)
    goal = camera_pose_of(resp["goal"])
    g = s.layers.query.goal
    np.testing.assert_allclose(s.frame.to_world(np.asarray(g.position)), goal[:3], atol=TOL)
    np.testing.assert_allclose(np.asarray(g.wxyz), xyzw_to_wxyz(goal[3:]), atol=1e-6)
    coarse, _ = path_points(resp)
    if len(coarse) > 1:
        pts = s.frame.to_world(np.asarray(s.layers.query.coarse.points, np.float64))[:, 0]
        np.testing.assert_allclose(pts - [0, 0, s.frame.lift], coarse[:-1], atol=TOL)
    # The service's heatmap, drawn on the plan's free cells (not on the buildings).
    from test_viewer import cell_samples

    s.heatmap_panel.opacity.value = 1.0
    hm = s.heatmap
    img = np.asarray(s.layers.heatmap.image.image)
    up = s.layers.heatmap.upsample
    assert img.shape == (hm["sims"].shape[0] * up, hm["sims"].shape[1] * up, 3)
    X, Y = np.meshgrid(hm["xs"], hm["ys"])
    on_buildings = ~s.lamp_map.floorplan.is_free(np.stack([X.ravel(), Y.ravel()], 1)).reshape(X.shape)
    drawn = hm["mask"]
    assert on_buildings.any() and drawn[on_buildings].mean() < drawn[~on_buildings].mean()
    cells, floor = cell_samples(s)
    lo, hi = s.color_range
    np.testing.assert_array_equal(cells[drawn], C.viridis(hm["sims"][drawn], lo, hi))
    np.testing.assert_array_equal(cells[~drawn], floor[~drawn])
    assert "κ" in s.query_panel.result.content


def test_post_query_with_client_id_appears_live(served, session):
    client, services = served
    v, s = services.viewer, session
    assert v.live.on
    example = {**services.demo_example, "client_id": "amr-07"}
    r = client.post("/v1/query", json=example)
    assert r.status_code == 200, r.text
    resp = r.json()
    services.engine.feed.flush(10)
    assert v.wait_live(10)
    entry = v.live.entries[0]
    assert entry.query_id == resp["query_id"] and entry.client_id == "amr-07"
    goal = camera_pose_of(resp["goal"])
    np.testing.assert_allclose(s.frame.to_world(np.asarray(s.layers.live.goals[entry.seq].position)), goal[:3],
                               atol=TOL)
    assert "amr-07" in s.layers.live.tags and "[amr-07]" in s.live_panel.list.content
    # The viewer's own queries never show up as live ones.
    n = len(v.live.entries)
    s.run_query(example["goal"]["text"], heatmap=False)
    services.engine.feed.flush(10)
    assert v.wait_live(10) and len(v.live.entries) == n
    # A bad client_id is refused with a clear 400/422, never a 500.
    bad = client.post("/v1/query", json={**services.demo_example, "client_id": "no spaces allowed"})
    assert bad.status_code in (400, 422) and "client_id" in bad.text
