"""Multi-floor sites in the service: the site-file import (versioned in the database), GET
/v1/sites/{id} transitions, POST /v1/query across levels, the same legs as `lamp query`, and
the migration that adds the site files to an existing database."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from sqlalchemy import inspect, text

from app.db import make_engine, run_migrations

LEVELS = {"L1": 0.0, "L2": 4.0, "L3": 8.0}
DOOR = {"x": 8.0, "y": 8.0, "yaw": 0.0}  # a corridor crossing of the tiny site, driven on every level


def _site_doc(site="tower", **over) -> dict:
    doc = {"format": "lamp-site/1", "site": site, "robot_speed_mps": 1.0,
           "levels": {lv: {"elevation": e, "bundle": lv} for lv, e in LEVELS.items()},
           "lifts": [{"id": "LIFT-1", "levels": list(LEVELS), "doors": {lv: DOOR for lv in LEVELS},
                      "time_s": 20.0, "travel_s_per_m": 1.0}],
           "stairs": [{"id": "STAIRS-1", "type": "stairs", "length_m": 9.0,
                       "ends": [{"level": "L1", "x": 8.0, "y": 30.0}, {"level": "L2", "x": 8.0, "y": 30.0}]}]}
    doc.update(over)
    return doc


def _target(truth) -> dict:
    """A large object in the far east of the tiny site (x > 50)."""
    return next(o for o in truth["objects"] if o["size_class"] == "large" and o["center"][0] > 50)


@pytest.fixture(scope="module")
def tower(tmp_path_factory, tiny_bundle, tiny_site, clone):
    """Three levels of one site from the tiny map: L1 keeps only its western graph (x < 25), so a
    goal in the east scores best on L2/L3 and the route rides the lift."""
    root = tmp_path_factory.mktemp("tower")

    def west(g):
        return g.subgraph(np.flatnonzero(g.poses[:, 0] < 25.0)).largest_component()

    for lv, e in LEVELS.items():
        clone(tiny_bundle, root / lv, meta={"site": "tower", "level": lv, "elevation": e},
              graph_fn=west if lv == "L1" else None)
    (root / "site.yaml").write_text(yaml.safe_dump(_site_doc()))
    return {"root": root, "truth": tiny_site["truth"]}


@pytest.fixture
def tower_client(fresh_tiny_client, tower, auth):
    c = fresh_tiny_client
    data = c.app.state.services.settings.resolved_data_dir
    import shutil

    for lv in LEVELS:
        shutil.copytree(tower["root"] / lv, data / "incoming" / lv)
        r = c.post("/v1/admin/maps", json={"path": f"incoming/{lv}"}, headers=auth)
        assert r.status_code == 201, r.text
    return c


def _put_site(c, auth, doc, name="site.yaml", ctype="application/yaml"):
    body = yaml.safe_dump(doc) if ctype.endswith("yaml") else json.dumps(doc)
    return c.put("/v1/admin/sites/tower/site-file", content=body.encode(),
                 headers={**auth, "Content-Type": ctype, "X-Filename": name})


def _query(truth, **start) -> dict:
    o = _target(truth)
    return {"site_id": "tower", "goal": {"text": o["queries"][0]},
            "start": {"level_name": "L1", "position": {"x": 8.0, "y": 20.0, "z": 1.2}, "yaw": 0.0, **start}}


def test_site_file_import_transitions_and_cross_level_query(tower_client, tower, auth, problem):
    c = tower_client
    # Without a site file a query stays on its start level; level_name is required (3 levels).
    q = _query(tower["truth"])
    plain = c.post("/v1/query", json=q)
    assert plain.status_code == 200 and plain.json()["level_name"] == "L1" and plain.json()["transitions"] == []
    no_level = {**q, "start": {k: v for k, v in q["start"].items() if k != "level_name"}}
    problem(c.post("/v1/query", json=no_level), 422, "UNKNOWN_LEVEL")
    assert c.get("/v1/sites/tower").json()["transitions"] == []

    problem(_put_site(c, {}, _site_doc()), 401, "UNAUTHORIZED")
    problem(c.put("/v1/admin/sites/tower/site-file", content=b"x", headers={**auth, "Content-Type": "image/png"}),
            415, "UNSUPPORTED_MEDIA_TYPE")
    r = _put_site(c, auth, _site_doc())
    assert r.status_code == 200, r.text
    assert r.json()["site_version"] == 1 and {t["id"] for t in r.json()["transitions"]} == {"LIFT-1", "STAIRS-1"}
    site = c.get("/v1/sites/tower").json()
    assert site["site_version"] == 1
    lift = next(t for t in site["transitions"] if t["type"] == "lift")
    assert lift["levels"] == ["L1", "L2", "L3"] and lift["doors"]["L2"] == DOOR

    a = c.post("/v1/query", json=q)
    assert a.status_code == 200, a.text
    a = a.json()
    from app.schemas import QueryResponse  # the route does not re-validate its answer: this does

    assert QueryResponse.model_validate(a).model_dump(mode="json") == a
    assert a["level_name"] in ("L2", "L3") and a["site_version"] == 1
    assert [lg["level_name"] for lg in a["legs"]] == ["L1", a["level_name"]]
    (t,) = a["transitions"]
    assert (t["type"], t["id"], t["from_level"], t["to_level"]) == ("lift", "LIFT-1", "L1", a["level_name"])
    assert a["legs"][0]["fine_path"] is None and a["legs"][1]["fine_path"]["poses"]
    assert a["start"]["level_name"] == "L1" and set(a["level_scores"]) == set(LEVELS)
    g = a["goal"]["pose"]["position"]
    assert np.hypot(g["x"] - _target(tower["truth"])["center"][0], g["y"] - _target(tower["truth"])["center"][1]) \
        <= tower["truth"]["success_radius_m"]
    assert g["z"] == LEVELS[a["level_name"]]  # base_link at the goal level's floor

    # A new version replaces the old.
    r = _put_site(c, auth, _site_doc(robot_speed_mps=0.5), name="site.json", ctype="application/json")
    assert r.status_code == 200 and r.json()["site_version"] == 2
    assert c.post("/v1/query", json=q).json()["site_version"] == 2
    # A declared level whose map is deleted: the site's queries say so (503), never a 500.
    assert c.delete("/v1/admin/maps/tower/L3", headers=auth).status_code == 204
    body = problem(c.post("/v1/query", json=q), 503, "MAP_UNAVAILABLE")
    assert "'L3'" in body["detail"]


@pytest.mark.parametrize("mutate, pointer, words", [
    (lambda d: d["lifts"][0]["levels"].append("L9"), "/lifts/0/levels/3", "unknown level 'L9'"),
    (lambda d: d["lifts"][0]["doors"].update({"L2": {"x": 500.0, "y": 8.0}}), "/lifts/0/doors/L2",
     "off the map of level 'L2'"),
    (lambda d: d["stairs"][0].update({"id": "LIFT-1"}), "/stairs/0/id", "duplicate id 'LIFT-1'"),
    (lambda d: (d["levels"].pop("L3"), d["lifts"][0].update(levels=["L1", "L2"]), d["lifts"][0]["doors"].pop("L3")),
     "/levels/L3", "does not declare"),
    (lambda d: d.update({"site": "elsewhere"}), "/site", "'elsewhere'"),
])
def test_bad_site_files_are_422_naming_file_entry_and_field(tower_client, auth, problem, mutate, pointer, words):
    doc = _site_doc()
    mutate(doc)
    body = problem(_put_site(tower_client, auth, doc, name="tower-site.yaml"), 422, "BAD_SITE")
    assert "tower-site.yaml" in body["detail"] and words in body["detail"], body
    assert body["errors"][0]["pointer"] == pointer, body
    assert tower_client.get("/v1/sites/tower").json()["site_version"] is None  # nothing stored


def test_cli_and_http_return_the_same_legs(tower_client, tower, auth):
    c = tower_client
    assert _put_site(c, auth, _site_doc()).status_code == 200
    q = _query(tower["truth"])
    http = c.post("/v1/query", json=q).json()
    s = q["start"]
    out = subprocess.run([sys.executable, "-m", "lamp_core.cli", "query", str(tower["root"]), "--text",
                          q["goal"]["text"], "--level", "L1", "--start",
                          f"{s['position']['x']},{s['position']['y']},{s['position']['z']},{s['yaw']}", "--compact",
                          "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    cli = json.loads(out.stdout)

    def legs(a):
        return [{"level_name": lg["level_name"], "elevation_m": lg["elevation_m"], "coarse_path": lg["coarse_path"],
                 "fine_path": lg["fine_path"], "nav_path": [p["pose"] for p in lg["nav_path"]["poses"]]}
                for lg in a["legs"]]

    assert len(http["legs"]) == 2
    assert legs(cli) == legs(http)
    assert cli["transitions"] == http["transitions"] and cli["goal"] == http["goal"]


def test_migration_upgrades_an_existing_database(tmp_path):
    eng = make_engine(f"sqlite:///{tmp_path / 'old.db'}")
    run_migrations(eng, "0002_shared_maps")  # a database from before site files
    with eng.begin() as conn:
        conn.execute(text("INSERT INTO sites (id, site_id, created_at) VALUES (1, 'old-site', '2026-01-01')"))
    assert "site_plans" not in inspect(eng).get_table_names()
    run_migrations(eng)
    assert "site_plans" in inspect(eng).get_table_names()
    with eng.begin() as conn:
        assert conn.execute(text("SELECT site_id FROM sites")).scalar() == "old-site"
        conn.execute(text("INSERT INTO site_plans (site_id, version, document, sha256, source, created_at) "
                          "VALUES ('old-site', 1, '{}', 'x', 'site.yaml', '2026-01-02')"))
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0003_site_plans"
    eng.dispose()
