"""The viewer's multi-floor drawing: legs on their levels, a lift ride as a vertical segment,
the other levels stacked by elevation (web/site_layer.py)."""

from __future__ import annotations

import numpy as np

from web.layers import SceneFrame
from web.site_layer import SiteLayer, leg_routes, transition_segments


def _wp(x, y, z):
    return {"level_name": "?", "pose": {"position": {"x": x, "y": y, "z": z},
                                       "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}, "yaw": 0.0}


def _answer():
    """A two-leg answer shaped as lamp_core.query.run_query gives it: L1 (z 0) to the lift at
    (0, 0), ride to L3 (z 8), then to the goal."""
    leg1 = {"level_name": "L1", "elevation_m": 0.0, "fine_path": None,
            "coarse_path": {"waypoints": [_wp(8, 2, 0), _wp(4, 0, 0), _wp(0, 0, 0)]}}
    leg2 = {"level_name": "L3", "elevation_m": 8.0,
            "coarse_path": {"waypoints": [_wp(0, 0, 8), _wp(6, 6, 8)]},
            "fine_path": {"poses": [_wp(6, 6, 8), _wp(6, 8, 8)]}}
    t = {"type": "lift", "id": "LIFT-A", "from_level": "L1", "to_level": "L3", "cost_m": 28.0,
         "from_pose": {"x": 0.0, "y": 0.0, "yaw": 0.0}, "to_pose": {"x": 0.0, "y": 0.0, "yaw": 0.0}}
    return {"legs": [leg1, leg2], "transitions": [t]}


class _Handle:
    def __init__(self, log, kind, name, args, kw):
        self.log, self.kind, self.name, self.args, self.kw = log, kind, name, args, kw
        self.point_size = kw.get("point_size", 0.3)

    def remove(self):
        self.log.remove(self)


class _Scene:
    """Records what a viser scene would be asked to draw."""

    def __init__(self):
        self.drawn: list[_Handle] = []

    def __getattr__(self, kind):
        def add(name, *args, **kw):
            h = _Handle(self.drawn, kind, name, args, kw)
            self.drawn.append(h)
            return h
        return add


def test_legs_and_vertical_transition():
    a = _answer()
    legs = leg_routes(a)
    assert [lv for lv, _ in legs] == ["L1", "L3"]
    assert np.allclose(legs[0][1][-1], [0, 0, 0]) and np.allclose(legs[1][1][-1], [6, 8, 8])
    seg = transition_segments(a)
    assert seg.shape == (1, 2, 3) and np.allclose(seg[0], [[0, 0, 0], [0, 0, 8]])  # straight up the shaft
    assert transition_segments({"legs": a["legs"][:1], "transitions": []}).shape == (0, 2, 3)


def test_site_layer_draws_other_legs_and_rides_then_clears():
    scene = _Scene()
    layer = SiteLayer(scene)
    frame = SceneFrame(np.array([0.0, 0.0, 0.0]), 20.0, 0.5, lift=0.03)
    layer.draw_route(frame, _answer())
    names = [h.name for h in scene.drawn]
    assert "/lamp/site/route/leg0" in names and "/lamp/site/route/transitions" in names
    assert not any(n.endswith("leg1") for n in names)  # the goal's leg is the query layer's
    ride = next(h for h in scene.drawn if h.name == "/lamp/site/route/transitions")
    pts = np.asarray(ride.args[0])
    assert pts.shape == (1, 2, 3) and pts[0, 1, 2] - pts[0, 0, 2] > 0  # drawn upwards
    layer.clear()
    assert scene.drawn == []
    layer.draw_route(frame, {"legs": _answer()["legs"][1:], "transitions": []})  # one level: nothing extra
    assert scene.drawn == []


def test_other_levels_stacked_by_elevation():
    class _M:
        def __init__(self, z, elevation):
            self.graph = type("G", (), {"poses": np.array([[0, 0, z, 0, 0, 0, 1], [5, 5, z, 0, 0, 0, 1.0]])})()
            self.elevation = elevation

    scene = _Scene()
    layer = SiteLayer(scene)
    frame = SceneFrame(np.array([0.0, 0.0, 0.0]), 20.0, 0.5, lift=0.03)
    layer.draw_levels(frame, [("L2", _M(5.2, 4.0)), ("L3", _M(9.2, 8.0))], 0.3)
    clouds = [h for h in scene.drawn if h.kind == "add_point_cloud"]
    zs = [float(np.asarray(h.args[0])[:, 2].mean()) for h in clouds]
    assert len(clouds) == 2 and zs[1] > zs[0] > 0
    assert {h.args[0] for h in scene.drawn if h.kind == "add_label"} == {"L2 (4.0 m)", "L3 (8.0 m)"}
