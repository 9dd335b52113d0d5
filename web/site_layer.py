"""Multi-floor sites in the viewer: the other levels stacked by elevation, and a route's legs on
their levels with each lift or stair ride as a vertical segment.

Everything is drawn in the frame of the level shown (``SceneFrame``): world z is kept, so a
level 4 m up appears 4 m above the one shown (levels share one x-y origin, REP 103 z up).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import colors as C
from .layers import SceneFrame, _remove, draw_path

OTHER_LEVEL_COLOR = (150, 150, 160)
"""Nodes of the levels not shown (``All levels``)."""
TRANSITION_COLOR = (230, 120, 20)
"""A lift or stair ride between two legs."""


def _xyz(pose_like: dict) -> list[float]:
    p = (pose_like.get("pose") or {}).get("position") or {}
    return [float(p["x"]), float(p["y"]), float(p.get("z", 0.0))]


def leg_routes(response: dict) -> list[tuple[str, np.ndarray]]:
    """``[(level_name, [P, 3])]``: every leg's coarse waypoints (base_link, at the leg's floor)
    plus its fine path where it has one, in driving order."""
    out = []
    for leg in response.get("legs") or []:
        pts = [_xyz(w) for w in (leg.get("coarse_path") or {}).get("waypoints") or []]
        pts += [_xyz(p) for p in ((leg.get("fine_path") or {}).get("poses") or [])]
        out.append((str(leg.get("level_name")), np.asarray(pts, dtype=np.float64).reshape(-1, 3)))
    return out


def transition_segments(response: dict) -> np.ndarray:
    """``[T, 2, 3]`` one vertical segment per transition: from its door at the elevation of the leg
    it ends to its door at the elevation of the leg it starts (world, m)."""
    legs = response.get("legs") or []
    segs = []
    for i, t in enumerate(response.get("transitions") or []):
        if i + 1 >= len(legs):
            break
        a, b = t["from_pose"], t["to_pose"]
        segs.append([[a["x"], a["y"], float(legs[i]["elevation_m"])], [b["x"], b["y"], float(legs[i + 1]["elevation_m"])]])
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 3)


class SiteLayer:
    """The other levels of the site (optional) and the legs of a multi-level route."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.levels: list[Any] = []
        self.route: list[Any] = []

    def draw_levels(self, frame: SceneFrame, maps: list[tuple[str, Any]], point_size: float) -> None:
        """Node clouds of ``maps`` (``[(level_name, LampMap)]``, the shown level left out) at their
        own heights, with a label per level."""
        self.clear_levels()
        sc = self.scene
        for name, m in maps:
            pts = np.asarray(m.graph.poses, dtype=np.float64)[:, :3]
            if not len(pts):
                continue
            s = frame.to_scene(pts).astype(np.float32)
            self.levels.append(sc.add_point_cloud(f"/lamp/site/levels/{name}/nodes", s,
                                                  np.tile(np.array(OTHER_LEVEL_COLOR, np.uint8), (len(s), 1)),
                                                  point_size=point_size * 0.7, point_shape="circle",
                                                  precision="float32", point_shading="flat"))
            lo = pts.min(0)
            self.levels.append(sc.add_label(f"/lamp/site/levels/{name}/label",
                                            f"{name} ({float(getattr(m, 'elevation', 0.0)):.1f} m)",
                                            position=frame.to_scene(np.array([lo[0], lo[1], lo[2]])),
                                            font_screen_scale=0.8, anchor="bottom-left"))

    def draw_route(self, frame: SceneFrame, response: dict) -> None:
        """The legs that do not end at the goal (the query layer draws the goal's leg) and a
        vertical segment per transition. Nothing for a one-level answer."""
        self.clear_route()
        legs = leg_routes(response)
        if len(legs) < 2:
            return
        sc = self.scene
        for i, (name, pts) in enumerate(legs[:-1]):
            h = draw_path(sc, f"/lamp/site/route/leg{i}", frame, pts, C.COARSE_PATH_COLOR, 5.0)
            if h is not None:
                self.route.append(h)
        segs = transition_segments(response)
        if len(segs):
            self.route.append(sc.add_line_segments("/lamp/site/route/transitions",
                                                   frame.to_scene(segs.reshape(-1, 3)).reshape(-1, 2, 3)
                                                   .astype(np.float32), colors=TRANSITION_COLOR, thickness=6.0,
                                                   thickness_units="screen"))
            for i, (t, seg) in enumerate(zip(response.get("transitions") or [], segs)):
                mid = frame.to_scene(seg.mean(0))
                self.route.append(sc.add_label(f"/lamp/site/route/transition{i}",
                                               f"{t.get('type')} {t.get('id')}: {t.get('from_level')} → "
                                               f"{t.get('to_level')}", position=mid, font_screen_scale=0.7,
                                               anchor="center-left"))

    def clear_levels(self) -> None:
        for h in self.levels:
            _remove(h)
        self.levels = []

    def clear_route(self) -> None:
        for h in self.route:
            _remove(h)
        self.route = []

    def clear(self) -> None:
        self.clear_levels()
        self.clear_route()
