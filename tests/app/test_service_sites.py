"""GET /v1/sites, site detail, nodes, edges and heatmaps on the tiny simulated site."""

from __future__ import annotations

import io

import numpy as np
import pytest


def _map(client):
    return client.app.state.services.registry.get("sim-tiny", "L1").map


def test_list_and_get_site(tiny_client):
    d = tiny_client.get("/v1/sites").json()
    assert d["count"] == 1 and d["data"][0]["site_id"] == "sim-tiny"
    site = tiny_client.get("/v1/sites/sim-tiny").json()
    assert site["site_id"] == "sim-tiny" and site["simulated"] is True
    (lv,) = site["levels"]
    m = _map(tiny_client)
    assert lv["level_name"] == "L1" and lv["node_count"] == len(m.graph.poses)
    assert lv["edge_count"] == len(m.graph.edges) and lv["embedding_dim"] == 384
    assert lv["encoder"] == "sentence-transformers:all-MiniLM-L6-v2"
    assert lv["bundle_version"] == 1 and lv["simulated"] is True and lv["loaded"] is True
    lo, hi = m.bounds()
    assert [lv["bounds"]["min"][k] for k in "xyz"] == pytest.approx(lo.tolist())
    assert [lv["bounds"]["max"][k] for k in "xyz"] == pytest.approx(hi.tolist())
    assert lv["elevation_m"] == pytest.approx(m.elevation)
    assert lv["updated_at"].endswith(("Z", "+00:00"))
    assert len(lv["sha256"]) == 64


def test_nodes_full_and_paged(tiny_client):
    m = _map(tiny_client)
    full = tiny_client.get("/v1/sites/sim-tiny/levels/L1/nodes").json()
    assert full["count"] == len(m.graph.poses) == len(full["data"])
    poses = np.array([[n["pose"]["position"][k] for k in "xyz"] + [n["pose"]["orientation"][k] for k in "xyzw"]
                      for n in full["data"]])
    assert np.allclose(poses, m.graph.poses, atol=1e-9)
    # camera_pose is the stored camera pose (pose, deprecated, the same); base_pose is base_link at the
    # level's ground height with heading yaw, as `pose` means in query answers
    assert all(n["camera_pose"] == n["pose"] for n in full["data"])
    for n in full["data"][:10]:
        b = n["base_pose"]
        assert b["position"]["z"] == m.elevation and (b["position"]["x"], b["position"]["y"]) == pytest.approx(
            (n["pose"]["position"]["x"], n["pose"]["position"]["y"]), abs=1e-3)
        assert 2 * np.arctan2(b["orientation"]["z"], b["orientation"]["w"]) == pytest.approx(n["yaw"], abs=1e-5) or \
            abs(abs(2 * np.arctan2(b["orientation"]["z"], b["orientation"]["w"]) - n["yaw"]) - 2 * np.pi) < 1e-5
    spec = tiny_client.get("/openapi.json").json()["components"]["schemas"]["NodePublic"]["properties"]
    assert spec["pose"].get("deprecated") is True
    assert [n["node_id"] for n in full["data"]] == list(range(len(poses)))
    assert set(full["data"][0]["scores"]) >= {"total"}
    assert full["data"][3]["scores"]["total"] == pytest.approx(float(m.graph.scores["total"][3]))
    page = tiny_client.get("/v1/sites/sim-tiny/levels/L1/nodes", params={"offset": 10, "limit": 5}).json()
    assert page["count"] == full["count"] and page["offset"] == 10 and page["limit"] == 5
    assert page["data"] == full["data"][10:15]


def test_edges(tiny_client):
    m = _map(tiny_client)
    d = tiny_client.get("/v1/sites/sim-tiny/levels/L1/edges").json()
    assert d["count"] == len(m.graph.edges)
    e0 = d["data"][0]
    assert [e0["u"], e0["v"]] == m.graph.edges[0].tolist()
    assert e0["length_m"] == pytest.approx(float(m.graph.lengths[0]))
    assert len(e0["polyline"]) == len(m.graph.polylines[0]) >= 2


def test_level_errors(tiny_client, problem):
    problem(tiny_client.get("/v1/sites/sim-tiny/levels/B7/nodes"), 422, "UNKNOWN_LEVEL")
    problem(tiny_client.get("/v1/sites/sim-tiny/levels/B7/heatmap", params={"text": "a"}), 422, "UNKNOWN_LEVEL")
    problem(tiny_client.get("/v1/sites/sim-tiny/levels/L1/nodes", params={"limit": 0}), 400, "BAD_REQUEST")


def test_heatmap_json_matches_core(tiny_client):
    from lamp_core.encoders import get_encoder

    m = _map(tiny_client)
    r = tiny_client.get("/v1/sites/sim-tiny/levels/L1/heatmap", params={"text": "a bench", "resolution": 3})
    assert r.status_code == 200, r.text
    d = r.json()
    H, W = len(d["ys"]), len(d["xs"])
    sims = np.array(d["sims"])
    assert sims.shape == (H, W) and H > 1 and W > 1
    assert d["min"] == pytest.approx(sims.min(), abs=1e-5) and d["max"] == pytest.approx(sims.max(), abs=1e-5)
    z = get_encoder(m.encoder_id).embed_text(["a bench"])[0]
    ref = m.similarity_grid(z, resolution=3.0)
    assert np.allclose(sims, ref.sims, atol=1e-5) and d["resolution_m"] == pytest.approx(ref.resolution)
    # max_cells coarsens the grid
    small = tiny_client.get("/v1/sites/sim-tiny/levels/L1/heatmap",
                            params={"text": "a bench", "resolution": 0.5, "max_cells": 50}).json()
    assert len(small["xs"]) * len(small["ys"]) <= 50 and small["resolution_m"] > 0.5


def test_heatmap_png(tiny_client):
    from PIL import Image

    from lamp_core.colormap import VIRIDIS_LUT as lut

    params = {"text": "a bench", "resolution": 3}
    d = tiny_client.get("/v1/sites/sim-tiny/levels/L1/heatmap", params=params).json()
    r = tiny_client.get("/v1/sites/sim-tiny/levels/L1/heatmap", params={**params, "format": "png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB"))
    sims = np.array(d["sims"])
    assert img.shape == (*sims.shape, 3)
    hi_y, hi_x = np.unravel_index(np.argmax(sims), sims.shape)
    lo_y, lo_x = np.unravel_index(np.argmin(sims), sims.shape)
    H = sims.shape[0]
    # Row 0 of the image is the largest y (north up); max -> yellow end, min -> purple end.
    assert tuple(img[H - 1 - hi_y, hi_x]) == tuple(lut[-1])
    assert tuple(img[H - 1 - lo_y, lo_x]) == tuple(lut[0])
    x0, x1, y0, y1 = (float(v) for v in r.headers["x-heatmap-extent"].split(","))
    assert x0 < x1 and y0 < y1


def test_heatmap_errors(tiny_client, problem):
    url = "/v1/sites/sim-tiny/levels/L1/heatmap"
    problem(tiny_client.get(url), 400, "BAD_REQUEST")  # text missing
    problem(tiny_client.get(url, params={"text": " "}), 422, "EMPTY_TEXT")
    problem(tiny_client.get(url, params={"text": "a", "resolution": 0}), 400, "BAD_REQUEST")
    problem(tiny_client.get(url, params={"text": "a", "format": "gif"}), 400, "BAD_REQUEST")


def test_openapi_examples_work_on_demo(tiny_client):
    spec = tiny_client.get("/openapi.json").json()
    examples = spec["paths"]["/v1/query"]["post"]["requestBody"]["content"]["application/json"]["examples"]
    assert set(examples) == {"text_goal", "text_goal_pose_stamped", "coarse_only"}
    for name, ex in examples.items():
        assert ex["value"]["site_id"] == "sim-tiny"
        r = tiny_client.post("/v1/query", json=ex["value"])
        assert r.status_code == 200, (name, r.text)
    assert "simulated" in spec["info"]["description"].lower()


def test_landing_page_lists_demo(tiny_client):
    r = tiny_client.get("/")
    assert r.status_code == 200
    assert "sim-tiny" in r.text and "simulated" in r.text and 'href="/docs"' in r.text
