"""Scene layers of one browser: each owns a branch of the scene tree and keeps its handles
as attributes. They draw in *scene* coordinates: world minus ``SceneFrame.origin``.

    /lamp/floor     FloorLayer    floor plan (Nav2 map) or the traversed area, a textured plane
    /lamp/level     LevelLayer    sampled nodes, traversal points, traversed edges
    /lamp/heatmap   HeatmapLayer  similarity heatmap over free / visited space
    /lamp/query     QueryLayer    start, goal (labelled), routes, numbered candidate markers
    /lamp/live      LiveLayer     the fleet's queries: goal markers, newest routes, one tag per robot
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import colors as C
from .convert import camera_pose_of, path_points, xyzw_to_wxyz
from .scene import (block_downsample_plan, grid_step, heatmap_layout, path_segments, plan_layout, plan_rgb,
                    traversed_grid, upsample_factor)

FRUSTUM_FOV = 0.9  # rad, vertical
FRUSTUM_ASPECT = 4 / 3


@dataclass(frozen=True)
class SceneFrame:
    """Where one level sits in a browser's scene."""

    origin: np.ndarray
    """``[3]`` world point at the scene origin (level centre at its elevation)."""
    extent: float
    """Horizontal size of the level (m, at least 1)."""
    marker: float
    """Size (m) of start/goal frustums; candidates and live markers are fractions of it."""
    lift: float = 0.03
    """Display layering (m): floor plan at ``-2 lift``, heatmap at ``-lift`` and routes at
    ``+lift`` around the level's ground, so routes on the ground are never under the heatmap."""

    def to_scene(self, p_world: np.ndarray) -> np.ndarray:
        return np.asarray(p_world, dtype=np.float64) - self.origin

    def to_world(self, p_scene: np.ndarray) -> np.ndarray:
        return np.asarray(p_scene, dtype=np.float64) + self.origin


def _remove(handle: Any) -> None:
    if handle is not None:
        handle.remove()


def _yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def draw_frustum(scene, name: str, frame: SceneFrame, pose: np.ndarray, color, scale: float, **kw) -> Any:
    p = np.asarray(pose, dtype=np.float64)
    return scene.add_camera_frustum(name, FRUSTUM_FOV, FRUSTUM_ASPECT, scale=scale, color=color, thickness=2.5,
                                    thickness_units="screen", wxyz=xyzw_to_wxyz(p[3:7]),
                                    position=frame.to_scene(p[:3]), **kw)


def draw_path(scene, name: str, frame: SceneFrame, points: np.ndarray, color, thickness: float) -> Any:
    segs = path_segments(points)  # [P-1, 2, 3]
    if len(segs) == 0:
        return None
    lifted = frame.to_scene(segs) + np.array([0.0, 0.0, frame.lift])
    return scene.add_line_segments(name, lifted.astype(np.float32), colors=color,
                                   thickness=thickness, thickness_units="screen")


class FloorLayer:
    """The level's floor plan as a textured ground plane under everything; without a plan,
    the area the robot traversed."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.plane: Any = None
        """The ground-plane image handle (or None)."""
        self.kind: str | None = None
        """``"floor plan"``, ``"traversed area"`` or None."""
        self.image: np.ndarray | None = None
        """The RGB texture last sent ``[H, W, 3]`` (opaque; row 0 at the plane's -y edge)."""
        self.layout: tuple[np.ndarray, float, float, float] | None = None
        """``(centre_xy [2] world, width, height, yaw)`` of the plane."""
        self.plan: Any = None
        """The occupancy grid drawn (a FloorPlan: the level's, or the traversed area as one)."""
        self.free_color: tuple[int, int, int] = C.FLOOR_FREE_COLOR

    def draw_plan(self, plan: Any, frame: SceneFrame, z: float, max_side: int, visible: bool = True) -> None:
        grid, f = block_downsample_plan(plan.grid, max_side)
        self.plan, self.free_color = plan, C.FLOOR_FREE_COLOR
        self._draw(plan_rgb(grid, C.FLOOR_FREE_COLOR, C.FLOOR_OCCUPIED_COLOR, C.FLOOR_UNKNOWN_COLOR),
                   plan_layout(plan, f), frame, z, "floor plan", visible)

    def draw_traversed(self, points_xy: np.ndarray, lo: np.ndarray, hi: np.ndarray, frame: SceneFrame, z: float,
                       resolution: float, radius: float, visible: bool = True) -> None:
        from lamp_core.floorplan import FloorPlan

        grid, origin = traversed_grid(points_xy, lo, hi, resolution, radius)
        h, w = grid.shape
        centre = np.array(origin) + np.array([w, h]) * resolution / 2
        self.plan = FloorPlan(grid=grid, resolution=resolution, origin=(origin[0], origin[1], 0.0),
                              source={"format": "traversal"})
        self.free_color = C.TRAVERSED_AREA_COLOR
        self._draw(plan_rgb(grid, C.TRAVERSED_AREA_COLOR, C.FLOOR_OCCUPIED_COLOR, C.FLOOR_UNKNOWN_COLOR),
                   (centre, w * resolution, h * resolution, 0.0), frame, z, "traversed area", visible)

    def colors_at(self, xy: np.ndarray) -> np.ndarray:
        """Floor colour ``[N, 3]`` uint8 at world points ``xy [N, 2]`` (unknown outside the plan)."""
        out = np.empty((len(xy), 3), dtype=np.uint8)
        out[:] = C.FLOOR_UNKNOWN_COLOR
        if self.plan is None:
            return out
        row, col, inside = self.plan.world_to_cell(xy)
        g = np.where(inside, self.plan.grid[row, col], -1)
        out[g == 0] = self.free_color
        out[g >= 65] = C.FLOOR_OCCUPIED_COLOR
        return out

    def _draw(self, img: np.ndarray, layout, frame: SceneFrame, z: float, kind: str, visible: bool) -> None:
        centre, w, h, yaw = layout
        self.plane = self.scene.add_image("/lamp/floor/plane", img, w, h, format="png",
                                          position=frame.to_scene(np.array([centre[0], centre[1], z])),
                                          wxyz=_yaw_wxyz(yaw), cast_shadow=False, receive_shadow=False,
                                          visible=visible)
        self.image, self.layout, self.kind = img, layout, kind

    def set_visible(self, visible: bool) -> None:
        if self.plane is not None:
            self.plane.visible = bool(visible)

    def clear(self) -> None:
        _remove(self.plane)
        self.plane = self.image = self.layout = self.kind = self.plan = None


class LevelLayer:
    """Sampled nodes (coloured by similarity after a query), traversal points, edges."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.nodes: Any = None
        self.traversal: Any = None
        self.edges: Any = None

    def draw(self, frame: SceneFrame, node_positions: np.ndarray, traversal: np.ndarray | None,
             edge_segments: np.ndarray, point_size: float, *, show_traversal: bool, show_edges: bool) -> None:
        sc = self.scene
        pts = frame.to_scene(node_positions).astype(np.float32)  # [K, 3]
        self.nodes = sc.add_point_cloud("/lamp/level/nodes", pts, np.tile(np.array(C.NODE_COLOR, np.uint8),
                                                                          (len(pts), 1)),
                                        point_size=point_size, point_shape="circle", precision="float32",
                                        point_shading="flat")
        if traversal is not None and len(traversal):
            self.traversal = sc.add_point_cloud(
                "/lamp/level/traversal", frame.to_scene(traversal).astype(np.float32),
                np.tile(np.array(C.TRAVERSAL_COLOR, np.uint8), (len(traversal), 1)), point_size=point_size * 0.4,
                point_shape="circle", precision="float32", point_shading="flat", visible=show_traversal)
        if len(edge_segments):
            self.edges = sc.add_line_segments("/lamp/level/edges", frame.to_scene(edge_segments).astype(np.float32),
                                              colors=C.EDGE_COLOR, thickness=1.5, thickness_units="screen",
                                              visible=show_edges)

    def color_nodes(self, colors: np.ndarray | None) -> None:
        """Per-node colours ``[K, 3]`` uint8 (None: back to the neutral colour); in place, so
        only the colours travel to the browser."""
        if self.nodes is None:
            return
        k = len(self.nodes.points)
        self.nodes.colors = colors if colors is not None else np.tile(np.array(C.NODE_COLOR, np.uint8), (k, 1))

    def clear(self) -> None:
        for h in (self.nodes, self.traversal, self.edges):
            _remove(h)
        self.nodes = self.traversal = self.edges = None


class HeatmapLayer:
    """The similarity heatmap: viridis over the cells of its mask, blended with the floor under
    it by ``opacity``; the floor's own colours elsewhere. One opaque texture: two stacked
    planes with transparent pixels hide each other in WebGL (depth writes), this never does."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.image: Any = None
        self.rgb: np.ndarray | None = None
        """The RGB texture last sent ``[H*u, W*u, 3]`` (row 0 at ``ys[0]``)."""
        self.upsample = 1
        """Texture pixels per heatmap cell side (``np.repeat`` factor)."""

    def draw(self, frame: SceneFrame, xs: np.ndarray, ys: np.ndarray, sims: np.ndarray, mask: np.ndarray,
             lo: float, hi: float, z: float, opacity: float, under: Callable[[np.ndarray], np.ndarray], *,
             max_side: int, max_upsample: int, visible: bool) -> None:
        """``under(xy [N, 2]) -> [N, 3]`` uint8: the floor's colour at world points."""
        u = upsample_factor(sims.shape, max_side, max_upsample)
        H, W = sims.shape
        dx, dy = grid_step(xs), grid_step(ys)
        px = xs[0] - dx / 2 + (np.arange(W * u) + 0.5) * dx / u  # texture pixel centres
        py = ys[0] - dy / 2 + (np.arange(H * u) + 0.5) * dy / u
        X, Y = np.meshgrid(px, py)
        floor = under(np.stack([X.ravel(), Y.ravel()], 1)).reshape(H * u, W * u, 3).astype(np.float64)
        vir = np.repeat(np.repeat(C.viridis(sims, lo, hi), u, 0), u, 1).astype(np.float64)  # [H*u, W*u, 3]
        m = np.repeat(np.repeat(np.asarray(mask, bool), u, 0), u, 1)[..., None]
        img = np.where(m, opacity * vir + (1.0 - opacity) * floor, floor).round().astype(np.uint8)
        centre, w, h = heatmap_layout(xs, ys, z)
        self.image = self.scene.add_image("/lamp/heatmap/image", img, w, h, format="png",
                                          position=frame.to_scene(centre), cast_shadow=False,
                                          receive_shadow=False, visible=visible)
        self.rgb, self.upsample = img, u

    def set_visible(self, visible: bool) -> None:
        if self.image is not None:
            self.image.visible = bool(visible)

    def clear(self) -> None:
        _remove(self.image)
        self.image = self.rgb = None


class QueryLayer:
    """This browser's query: start frustum, goal frustum with the only text label, coarse
    and fine routes, and small numbered candidate markers (details on click)."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.start: Any = None
        self.goal: Any = None
        self.goal_label: Any = None
        self.coarse: Any = None
        self.fine: Any = None
        self.candidates: list[Any] = []
        """Clickable marker per candidate (rank order)."""
        self.candidate_numbers: list[Any] = []
        """Rank number labels (one per candidate not on top of the goal)."""

    def draw_start(self, frame: SceneFrame, pose: np.ndarray) -> None:
        self.start = draw_frustum(self.scene, "/lamp/query/start", frame, pose, C.START_COLOR, frame.marker)

    def draw_answer(self, frame: SceneFrame, response: dict, goal_text: str,
                    on_candidate: Callable[[int], None], label_candidates: bool = False) -> None:
        self.clear_answer()
        sc, s = self.scene, frame.marker
        coarse, fine = path_points(response)
        self.coarse = draw_path(sc, "/lamp/query/coarse_path", frame, coarse, C.COARSE_PATH_COLOR, 5.0)
        self.fine = draw_path(sc, "/lamp/query/fine_path", frame, fine, C.FINE_PATH_COLOR, 4.0)
        goal = response.get("goal") or {}
        g = camera_pose_of(goal, "/goal")
        self.goal = draw_frustum(sc, "/lamp/query/goal", frame, g, C.GOAL_COLOR, s)
        score, kappa = goal.get("score"), goal.get("kappa")
        text = f"goal: {goal_text}"
        if isinstance(score, (int, float)):
            text += f"  ({score:.2f}"
            text += f", κ {kappa:.0f})" if isinstance(kappa, (int, float)) else ")"
        self.goal_label = sc.add_label("/lamp/query/goal_label", text,
                                       position=frame.to_scene(g[:3]) + np.array([0.0, 0.0, 0.9 * s]),
                                       font_screen_scale=0.9, anchor="bottom-center")
        for i, cand in enumerate(response.get("candidates") or []):
            p = camera_pose_of(cand, f"/candidates/{i}")
            pos = frame.to_scene(p[:3])
            h = sc.add_icosphere(f"/lamp/query/candidates/{i}", radius=0.18 * s, color=C.CANDIDATE_COLOR,
                                 subdivisions=2, position=pos, cast_shadow=False, receive_shadow=False)
            h.on_click(lambda _ev, i=i: on_candidate(i))
            self.candidates.append(h)
            if np.linalg.norm(p[:2] - g[:2]) < 0.6 * s:
                continue  # on top of the goal: its label says enough, numbers would pile up on it
            txt = f"{i + 1}"
            if label_candidates and isinstance(cand.get("score"), (int, float)):
                txt += f" {cand['score']:.2f}"
            self.candidate_numbers.append(sc.add_label(f"/lamp/query/candidate_numbers/{i}", txt,
                                                       position=pos + np.array([0.0, 0.0, 0.25 * s]),
                                                       font_screen_scale=0.55, anchor="bottom-center"))

    def highlight_candidate(self, index: int | None) -> None:
        for i, h in enumerate(self.candidates):
            h.color = C.SELECTED_COLOR if i == index else C.CANDIDATE_COLOR

    def clear_answer(self) -> None:
        for h in (self.goal, self.goal_label, self.coarse, self.fine, *self.candidates, *self.candidate_numbers):
            _remove(h)
        self.goal = self.goal_label = self.coarse = self.fine = None
        self.candidates, self.candidate_numbers = [], []

    def clear(self) -> None:
        self.clear_answer()
        _remove(self.start)
        self.start = None


class LiveLayer:
    """The fleet's queries on this level: a small goal marker per query (clickable), the
    routes of the newest few, one tag per robot at its latest goal (never one per query),
    and the selected query's route and goal frustum."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.goals: dict[int, Any] = {}
        """Goal marker per entry ``seq``."""
        self.routes: dict[int, list[Any]] = {}
        """Coarse and fine route handles per entry ``seq`` (newest ``live_routes`` only)."""
        self.tags: dict[str, Any] = {}
        """One label per ``client_id``, at that robot's latest goal."""
        self.selected: list[Any] = []
        """Handles drawing the selected entry (route, goal frustum)."""
        self.selected_seq: int | None = None

    def draw(self, frame: SceneFrame, entries: list, n_routes: int, on_click: Callable[[int], None]) -> None:
        """``entries``: LiveEntry, newest first, all on this level."""
        self.clear()
        sc, s = self.scene, frame.marker
        routes_left = n_routes
        for e in entries:
            try:
                g = camera_pose_of(e.response.get("goal"), "/goal")
                coarse, fine = path_points(e.response)
            except Exception:  # noqa: BLE001 - an answer without a drawable goal is listed, not drawn
                continue
            col = C.client_color(e.client_id, e.seq)
            h = sc.add_icosphere(f"/lamp/live/goals/{e.seq}", radius=0.22 * s, color=col, subdivisions=2,
                                 position=frame.to_scene(g[:3]), cast_shadow=False, receive_shadow=False)
            h.on_click(lambda _ev, seq=e.seq: on_click(seq))
            self.goals[e.seq] = h
            if routes_left > 0:
                routes_left -= 1
                self.routes[e.seq] = [x for x in (
                    draw_path(sc, f"/lamp/live/routes/{e.seq}/coarse", frame, coarse, col, 2.5),
                    draw_path(sc, f"/lamp/live/routes/{e.seq}/fine", frame, fine, col, 1.5)) if x is not None]
            if e.client_id and e.client_id not in self.tags:  # newest first: the robot's latest goal
                self.tags[e.client_id] = sc.add_label(
                    f"/lamp/live/tags/{len(self.tags)}", e.client_id,
                    position=frame.to_scene(g[:3]) + np.array([0.0, 0.0, 0.35 * s]), font_screen_scale=0.6,
                    anchor="bottom-center")

    def select(self, frame: SceneFrame, entry) -> None:
        for h in self.selected:
            _remove(h)
        self.selected, self.selected_seq = [], None
        if entry is None:
            return
        coarse, fine = path_points(entry.response)
        g = camera_pose_of(entry.response.get("goal"), "/goal")
        sc = self.scene
        self.selected = [x for x in (
            draw_path(sc, "/lamp/live/selected/coarse", frame, coarse, C.SELECTED_COLOR, 5.0),
            draw_path(sc, "/lamp/live/selected/fine", frame, fine, C.SELECTED_COLOR, 4.0),
            draw_frustum(sc, "/lamp/live/selected/goal", frame, g, C.SELECTED_COLOR, 0.8 * frame.marker))
            if x is not None]
        self.selected_seq = entry.seq

    def clear(self) -> None:
        for h in [*self.goals.values(), *self.tags.values(), *(x for r in self.routes.values() for x in r)]:
            _remove(h)
        self.goals, self.routes, self.tags = {}, {}, {}
