"""Multi-floor sites: the site file, the joined graph, the cross-level query (lamp_core.site)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from sites import make_site, site_doc, unit

from lamp_core.errors import QueryError
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.query import run_query
from lamp_core.site import (SiteError, load_site_file, parse_site, read_site_text,
                            write_site_file)


def start_at(x, y, level_z=0.0, yaw=0.0):
    return np.concatenate([[x, y, level_z + 1.2], camera_quat_from_yaw(yaw)])


# ------------------------------------------------------------------ the site file
def test_site_file_round_trip(tmp_path):
    spec = parse_site(site_doc(), "a.yaml")
    for name in ("site.yaml", "site.json"):
        p = write_site_file(spec, tmp_path / name)
        back = load_site_file(p)
        assert back.to_dict() == spec.to_dict()
    assert load_site_file(tmp_path).source.endswith("site.yaml")  # a directory finds its site.yaml
    kinds = {(t["type"], t["id"]) for t in spec.transitions()}
    assert kinds == {("lift", "LIFT-A"), ("stairs", "STAIRS-A")}


def _bad(mutate):
    doc = copy.deepcopy(site_doc())
    mutate(doc)
    return doc


@pytest.mark.parametrize("mutate, entry, field, words", [
    (lambda d: d["lifts"][0]["levels"].append("L9"), "lifts[0] 'LIFT-A'", "levels[3]", "unknown level 'L9'"),
    (lambda d: d["lifts"][0]["doors"].update({"L7": {"x": 0, "y": 0}}), "lifts[0] 'LIFT-A'", "doors.L7",
     "unknown level 'L7'"),
    (lambda d: d["stairs"][0]["ends"][1].update({"level": "B2"}), "stairs[0] 'STAIRS-A'", "ends[1].level",
     "unknown level 'B2'"),
    (lambda d: d["stairs"][0].update({"id": "LIFT-A"}), "stairs[0]", "id", "duplicate id 'LIFT-A'"),
    (lambda d: d["lifts"].append(copy.deepcopy(d["lifts"][0])), "lifts[1]", "id", "duplicate id"),
    (lambda d: d["lifts"][0]["doors"]["L2"].pop("y"), "lifts[0] 'LIFT-A'", "doors.L2.y", "missing"),
    (lambda d: d["lifts"][0].update({"time_s": -1}), "lifts[0] 'LIFT-A'", "time_s", ">= 0"),
    (lambda d: d["stairs"][0].update({"length_m": "long"}), "stairs[0] 'STAIRS-A'", "length_m", "finite number"),
    (lambda d: d["stairs"][0].update({"type": "escalator"}), "stairs[0] 'STAIRS-A'", "type", "'stairs' or 'ramp'"),
    (lambda d: d["lifts"][0].update({"speed": 2}), "lifts[0] 'LIFT-A'", "speed", "unknown field"),
    (lambda d: d["lifts"][0]["doors"].pop("L3"), "lifts[0] 'LIFT-A'", "doors.L3", "no door"),
])
def test_bad_site_file_names_file_entry_and_field(tmp_path, mutate, entry, field, words):
    p = tmp_path / "bad-site.yaml"
    p.write_text(json.dumps(_bad(mutate)))
    with pytest.raises(SiteError) as e:
        load_site_file(p)
    msg = str(e.value)
    assert str(p) in msg and entry in msg and f"field '{field}'" in msg and words in msg, msg
    assert e.value.code == "BAD_SITE" and e.value.field == field


def test_lift_door_off_the_map_names_file_entry_and_field():
    doc = site_doc()
    doc["lifts"][0]["doors"]["L2"] = {"x": 40.0, "y": 0.0}
    with pytest.raises(SiteError) as e:
        make_site({}, doc)
    msg = str(e.value)
    assert "test-site.yaml" in msg and "lifts[0] 'LIFT-A'" in msg and "field 'doors.L2'" in msg
    assert "off the map of level 'L2'" in msg and "30.00 m" in msg


def test_duplicate_yaml_keys_are_refused():
    text = "site: s\nlevels:\n  L1: {elevation: 0}\n  L1: {elevation: 4}\n"
    with pytest.raises(SiteError, match="duplicate key 'L1'"):
        read_site_text(text, "dup.yaml")
    with pytest.raises(SiteError, match="duplicate key 'L1'"):
        read_site_text('{"site": "s", "levels": {"L1": {}, "L1": {}}}', "dup.json")


def test_one_encoder_per_site():
    from sites import level_map

    from lamp_core.site import Site

    spec = parse_site(site_doc(), "enc.yaml")
    maps = {lv: level_map("test-site", lv, spec.levels[lv].elevation, [],
                          encoder="test:other" if lv == "L3" else "test:enc") for lv in spec.levels}
    with pytest.raises(SiteError) as e:
        Site(spec, maps)
    assert e.value.code == "ENCODER_MISMATCH" and "L3: test:other" in str(e.value)


# ------------------------------------------------------------------ the joined graph
def test_joined_graph_has_the_lift_edges():
    site = make_site({})
    J = site.joined
    edges = {(a, b): w for _, a, b, w in J.lift_edges()}
    # One edge per pair of served levels; cost = (20 s + 1 s/m * |dz|) * 1 m/s.
    assert edges == {("L1", "L2"): 24.0, ("L1", "L3"): 28.0, ("L2", "L3"): 24.0}
    M = J.matrix(allow_stairs=False)
    doors = {p.level: J.portal_base + i for i, p in enumerate(J.portals) if p.kind == "lift"}
    assert M[doors["L1"], doors["L3"]] == pytest.approx(28.0)
    # Each door is linked to the nearest graph node of its level (node 0 at (0, 0)).
    for i, p in enumerate(J.portals):
        if p.kind == "lift":
            assert p.link_node == 0 and M[J.portal_base + i, J.node(p.level, 0)] > 0


def test_stairs_only_when_allowed():
    site = make_site({"L2": [(10.0, 10.0, 3)]})
    z = unit(3)
    s = start_at(10.0, 10.0)  # on L1 at the stairs; the lift is 20 m away
    no = site.query(z, s, "L1")
    assert [t.type for t in no.transitions] == ["lift"]
    yes = site.query(z, s, "L1", allow_stairs=True)
    assert [(t.type, t.id, t.from_level, t.to_level) for t in yes.transitions] == [("stairs", "STAIRS-A", "L1", "L2")]
    assert yes.route_cost_m < no.route_cost_m
    doc = site_doc()
    doc["stairs"][0]["robot_usable"] = False  # never, whatever the query allows
    closed = make_site({"L2": [(10.0, 10.0, 3)]}, doc)
    assert [t.type for t in closed.query(z, s, "L1", allow_stairs=True).transitions] == ["lift"]


def test_goal_on_another_level_gives_legs_in_order_with_a_transition():
    site = make_site({"L1": [(10.0, 4.0, 2)], "L3": [(6.0, 8.0, 5)]})
    res = site.query(unit(5), start_at(8.0, 2.0), "L1")
    assert res.goal_level == "L3" and [lg.level for lg in res.legs] == ["L1", "L3"]
    (t,) = res.transitions
    assert (t.type, t.id, t.from_level, t.to_level) == ("lift", "LIFT-A", "L1", "L3")
    first, last = res.legs
    assert np.allclose(first.waypoints[0, :2], [8.0, 2.0]) and np.allclose(first.waypoints[-1, :2], [0.0, 0.0])
    assert np.allclose(last.waypoints[0, :2], [0.0, 0.0])
    assert np.linalg.norm(res.result.goal_pose[:2] - [6.0, 8.0]) < 2.5
    assert res.level_scores["L3"] > res.level_scores["L1"]
    assert res.route_cost_m == pytest.approx(first.length_m + t.cost_m + last.length_m + res.result.fine_length_m)


def test_goal_on_the_start_level_is_the_single_level_query():
    site = make_site({"L2": [(6.0, 6.0, 4)], "L3": [(2.0, 2.0, 4)]})
    site.maps["L3"].field.scale.data[:] = 0.5  # the L3 spot is weaker
    s = start_at(0.0, 10.0, 4.0)
    res = site.query(unit(4), s, "L2")
    direct = site.maps["L2"].query(unit(4), s)
    assert res.goal_level == "L2" and len(res.legs) == 1 and res.transitions == []
    assert np.allclose(res.result.goal_pose, direct.goal_pose) and res.legs[0].nodes == list(direct.coarse_nodes)


def test_level_name_is_required_on_a_multi_level_site():
    site = make_site({})
    with pytest.raises(QueryError) as e:
        site.query(unit(1), start_at(0, 0), None)
    assert e.value.code == "UNKNOWN_LEVEL" and e.value.pointer == "/start/level_name"
    with pytest.raises(QueryError) as e:
        site.query(unit(1), start_at(0, 0), "L9")
    assert e.value.code == "UNKNOWN_LEVEL"


def test_no_transition_to_the_goal_level_is_no_valid_route():
    doc = site_doc(stairs=False, lift_levels=("L1", "L2"))
    site = make_site({"L3": [(4.0, 4.0, 6)]}, doc)
    with pytest.raises(QueryError) as e:
        site.query(unit(6), start_at(0, 0), "L1")
    assert e.value.code == "NO_VALID_ROUTE" and "'L3'" in str(e.value)


def test_run_site_query_answer():
    site = make_site({"L3": [(6.0, 8.0, 5)]})
    req = {"goal": {"embedding": unit(5).tolist()},
           "start": {"level_name": "L1", "position": {"x": 8.0, "y": 2.0, "z": 1.2}, "yaw": 0.0}}
    a = run_query(site, req)
    assert a["level_name"] == "L3" and a["goal"]["level_name"] == "L3"
    assert [lg["level_name"] for lg in a["legs"]] == ["L1", "L3"]
    assert a["legs"][0]["fine_path"] is None and a["legs"][1]["fine_path"]["poses"]
    assert [lg["elevation_m"] for lg in a["legs"]] == [0.0, 8.0]
    assert a["legs"][0]["nav_path"]["poses"][-1]["pose"]["position"]["z"] == 0.0  # base_link at the floor
    assert a["transitions"] == [{**a["transitions"][0], "type": "lift", "id": "LIFT-A", "from_level": "L1",
                                 "to_level": "L3"}]
    assert a["start"]["level_name"] == "L1" and set(a["level_scores"]) == {"L1", "L2", "L3"}
    json.dumps(a)  # plain JSON
    with pytest.raises(QueryError) as e:
        run_query(site, {**req, "options": {"allow_stairs": "yes"}})
    assert e.value.code == "BAD_OPTIONS"
    assert a["coarse_path"] is None and a["nav_path"] is None  # the route lives in the legs, never copied
    # One level's answer: no legs (the top-level paths are the route), no transitions, the same goal
    # as the contract's run_query.

    same = {**req, "goal": {"embedding": unit(0).tolist()}}
    one = run_query(site, same)
    ref = run_query(site.maps["L1"], same, site_id="test-site")
    assert one["legs"] == [] and one["transitions"] == []
    assert one["goal"]["pose"] == ref["goal"]["pose"] and one["coarse_path"] == ref["coarse_path"]


def test_a_route_over_three_levels_has_a_leg_on_the_middle_one():
    doc = site_doc(lift_levels=("L2", "L3"))  # the lift skips L1: stairs to L2, then the lift
    site = make_site({"L3": [(6.0, 8.0, 7)]}, doc)
    res = site.query(unit(7), start_at(10.0, 8.0), "L1", allow_stairs=True)
    assert [lg.level for lg in res.legs] == ["L1", "L2", "L3"]
    assert [(t.type, t.from_level, t.to_level) for t in res.transitions] == [("stairs", "L1", "L2"),
                                                                           ("lift", "L2", "L3")]
    middle = res.legs[1]
    assert np.allclose(middle.waypoints[0, :2], [10.0, 10.0]) and np.allclose(middle.waypoints[-1, :2], [0.0, 0.0])
    assert middle.length_m >= 20.0 - 1e-6  # walked from the stairs to the lift across L2
    with pytest.raises(QueryError) as e:  # without stairs L1 has no way up
        site.query(unit(7), start_at(10.0, 8.0), "L1")
    assert e.value.code == "NO_VALID_ROUTE" and "allow_stairs" in str(e.value)
