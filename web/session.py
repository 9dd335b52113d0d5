"""One browser's view: its own site/level, start, query, overlays and GUI (viser's per-client
API), plus its drawing of the shared live fleet.

A ``ClientSession`` is made for each connected browser (``LampViewer`` does it on
``on_client_connect``) and dropped when it disconnects. Scene coordinates are world minus
``frame.origin`` (the level's centre at its elevation), so points stay small for float32
on the GPU even on city-scale sites. Every query goes through ``backend.query`` (the code
path of ``POST /v1/query``) and is drawn as returned.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from lamp_core.errors import LampError
from lamp_core.geometry import base_quat_from_yaw, camera_quat_from_yaw, yaw_from_camera_quat

from . import colors as C
from .backend import optional_method
from .convert import camera_pose_of, path_points, pose_to_json
from .layers import FloorLayer, HeatmapLayer, LevelLayer, LiveLayer, QueryLayer, SceneFrame
from .site_layer import SiteLayer
from .panels import (NONE, HeatmapPanel, LivePanel, MapPanel, QueryPanel, StatusPanel, entry_label,
                     set_options)
from .scene import (count_polyline_segments, densify_polylines, downsample_grid, edge_segments, fit_camera,
                    heatmap_mask, level_extent, polyline_segments, ray_plane_z)

if TYPE_CHECKING:  # pragma: no cover
    from .live import LiveEntry
    from .viewer import LampViewer

log = logging.getLogger(__name__)


class ViewerError(LampError, ValueError):
    """Bad use of the viewer (unknown site or level, empty goal text, ...)."""

    code = "VIEWER_ERROR"


def _field(obj: Any, name: str) -> Any:
    """Attribute or dict key ``name`` of a Heatmap-like object."""
    return obj[name] if isinstance(obj, dict) else getattr(obj, name)


class Layers:
    """The scene layers of one browser (``layers.py``)."""

    def __init__(self, scene) -> None:
        self.floor = FloorLayer(scene)
        self.level = LevelLayer(scene)
        self.heatmap = HeatmapLayer(scene)
        self.query = QueryLayer(scene)
        self.live = LiveLayer(scene)
        self.site = SiteLayer(scene)

    def clear(self) -> None:
        for layer in (self.floor, self.level, self.heatmap, self.query, self.live, self.site):
            layer.clear()
        self.live.select(None, None)  # type: ignore[arg-type]


class ClientSession:
    """State, panels and layers of one connected browser."""

    def __init__(self, viewer: "LampViewer", client: Any) -> None:
        self.viewer = viewer
        self.client = client
        self.backend = viewer.backend
        self.config = cfg = viewer.config
        self.lock = threading.RLock()
        self.syncing = False
        """Set while the session itself changes control values (their callbacks then do nothing)."""
        self.sites: list[dict] = []
        self.site_id: str | None = None
        self.level: str | None = None
        self.lamp_map: Any = None
        self.frame = SceneFrame(np.zeros(3), 1.0, 1.0)
        self.start_plane_z = 0.0
        """World z of the plane clicks are intersected with (median node height)."""
        self.start_pose: np.ndarray | None = None  # [7] world, xyzw (camera)
        self.visited_xy: np.ndarray | None = None  # [T, 2] positions the robot was at
        self.last_request: dict | None = None
        self.last_response: dict | None = None
        self.last_text: str | None = None
        self.node_similarities: np.ndarray | None = None  # [K]
        self.heatmap: dict | None = None  # {"xs", "ys", "sims", "mask", "height", "resolution"}
        self.color_range: tuple[float, float] | None = None
        self.selected_candidate: int | None = None
        self.selected_live: int | None = None
        self.ready = threading.Event()
        """Set once the browser's first view is drawn."""
        self.camera_target: tuple[np.ndarray, np.ndarray] | None = None
        """``(position, look_at)`` (scene coordinates) the viewer last moved this camera to."""
        self._hm_gen = 0
        self._hm_lock = threading.Lock()

        gui = client.gui
        self.status = StatusPanel(gui, self, cfg.title)
        self.map_panel = MapPanel(gui, self)
        self.query_panel = QueryPanel(gui, self, cfg.top_k, cfg.start_yaw_deg)
        self.heatmap_panel = HeatmapPanel(gui, self, cfg.heatmap_opacity, cfg.heatmap_mask)
        self.live_panel = LivePanel(gui, self, cfg.live_keep)
        self.layers = Layers(client.scene)
        client.scene.set_up_direction("+z")
        client.scene.on_click()(self.on_scene_click)

    # ------------------------------------------------------------------ helpers
    @property
    def client_id(self) -> int:
        return int(self.client.client_id)

    def guarded(self, event: Any, fn: Callable, *args, **kwargs) -> Any:
        """Run a GUI action; show errors in this browser's status line and as a notification."""
        try:
            return fn(*args, **kwargs)
        except LampError as e:
            self._report_error(f"{getattr(e, 'code', 'ERROR')}: {e}")
        except Exception as e:  # noqa: BLE001 - the GUI must survive a failing backend
            log.exception("viewer action failed")
            self._report_error(f"{type(e).__name__}: {e}")
        return None

    def _report_error(self, message: str) -> None:
        self.status.set(f"**Error** — {message}")
        try:
            self.client.add_notification("LAMP viewer", message, color="red", auto_close_seconds=8.0)
        except Exception:  # noqa: BLE001 - a notification is best effort
            pass

    @staticmethod
    def set_visible(handle: Any, visible: bool) -> None:
        if handle is not None:
            handle.visible = bool(visible)

    def _levels(self, site_id: str | None) -> list[str]:
        for s in self.sites:
            if str(s["site_id"]) == site_id:
                return [str(lv["level_name"]) for lv in s.get("levels", [])]
        return []

    def _sync(self, fn: Callable[[], None]) -> None:
        self.syncing = True
        try:
            fn()
        finally:
            self.syncing = False

    def _sync_dropdowns(self) -> None:
        def go() -> None:
            ids = [str(s["site_id"]) for s in self.sites]
            set_options(self.map_panel.site, ids, self.site_id)
            set_options(self.map_panel.level, self._levels(self.site_id), self.level)
        self._sync(go)

    # ------------------------------------------------------------------ map
    def refresh_sites(self) -> list[dict]:
        """Re-read ``backend.list_sites()``; keeps the selection if it still exists and redraws a
        level whose map was replaced."""
        sites = list(self.backend.list_sites())
        with self.lock:
            self.sites = sites
            ids = [str(s["site_id"]) for s in sites]
            if not ids:
                stage, _, detail = self.viewer.progress_info()
                self.status.set(f"Starting ({stage}): {detail}" if stage is not None else
                                "No maps are loaded. Import a map bundle, then press *Reload sites*.")
                self._sync_dropdowns()
                return sites
            keep = self.site_id in ids and self.level in self._levels(self.site_id)
            site = self.site_id if keep else ids[0]
            level = self.level if keep else (self._levels(site) or [None])[0]
            replaced = keep and self.backend.get_map(site, level) is not self.lamp_map
            if level is not None and (not keep or replaced):
                self.select(site, level)
            else:
                self._sync_dropdowns()
        return sites

    def on_site_chosen(self, event: Any, site: str) -> None:
        if self.syncing or site not in [str(s["site_id"]) for s in self.sites]:
            return
        levels = self._levels(site)
        if levels:
            self.guarded(event, self.select, site, levels[0])

    def on_level_chosen(self, event: Any, level: str) -> None:
        if self.syncing or self.site_id is None or level == self.level:
            return
        if level in self._levels(self.site_id):
            self.guarded(event, self.select, self.site_id, level)

    def select(self, site_id: str, level: str) -> None:
        """Show ``level`` of ``site_id`` in this browser: floor plan, nodes, edges, live fleet;
        clears this browser's earlier query."""
        with self.lock:
            ids = [str(s["site_id"]) for s in self.sites]
            if site_id not in ids:
                self.sites = list(self.backend.list_sites())
                ids = [str(s["site_id"]) for s in self.sites]
            if site_id not in ids:
                raise ViewerError(f"unknown site {site_id!r}; known sites: {ids}", code="UNKNOWN_SITE")
            levels = self._levels(site_id)
            if level not in levels:
                raise ViewerError(f"site {site_id!r} has no level {level!r}; levels: {levels}", code="UNKNOWN_LEVEL")
            lamp_map = self.backend.get_map(site_id, level)
            self.site_id, self.level, self.lamp_map = site_id, level, lamp_map
            self.last_request = self.last_response = self.last_text = None
            self.node_similarities = self.heatmap = self.color_range = None
            self.selected_candidate = self.selected_live = None
            with self.client.atomic():
                self.layers.clear()
                self._draw_level()
                self._draw_other_levels()
                self._draw_live(self.viewer.live.snapshot())
            self._sync_dropdowns()
            self._update_legend()
            self._sync(lambda: set_options(self.query_panel.candidate, [], None))
            self.query_panel.candidate_info.content = ""
            self.query_panel.result.content = "*No query yet.*"
            self.status.set(f"Showing **{site_id} / {level}**. Click the floor to move the start.")
            self.view_level()

    def _draw_level(self) -> None:
        m, cfg = self.lamp_map, self.config
        poses = np.asarray(m.graph.poses, dtype=np.float64)  # [K, 7]
        lo, hi = (np.asarray(b, dtype=np.float64) for b in m.bounds())
        elevation = float(getattr(m, "elevation", 0.0))
        extent = level_extent(lo, hi)
        marker = float(cfg.frustum_scale) if cfg.frustum_scale is not None else float(np.clip(extent / 40, 0.3, 8.0))
        self.frame = SceneFrame(np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, elevation]), extent, marker,
                                lift=max(0.03, extent / 1500.0))
        self.start_plane_z = float(np.median(poses[:, 2])) if len(poses) else elevation
        if cfg.point_size is not None:
            point_size = float(cfg.point_size)
        else:  # about half the mean node spacing, within [extent/500, extent/80]
            spacing = math.sqrt(max(float(np.prod(np.maximum(hi[:2] - lo[:2], 1.0))), 1.0) / max(len(poses), 1))
            point_size = float(np.clip(0.5 * spacing, extent / 500.0, extent / 80.0))
        trav = self._traversal_points()
        polylines = getattr(m.graph, "polylines", None)
        visited = trav if trav is not None and len(trav) else (
            densify_polylines(polylines, max(extent / 400, 0.25)) if polylines else poses[:, :3])
        self.visited_xy = np.asarray(visited, dtype=np.float64)[:, :2]
        segs, how = self._edge_segments(poses)
        mp = self.map_panel
        self.layers.level.draw(self.frame, poses[:, :3], trav, segs, point_size,
                               show_traversal=bool(mp.traversal_show.value), show_edges=bool(mp.edges_show.value))
        mp.traversal_show.disabled = trav is None or not len(trav)

        plan = getattr(m, "floorplan", None)
        floor_z = elevation - 2 * self.frame.lift
        if plan is not None:
            self.layers.floor.draw_plan(plan, self.frame, floor_z, cfg.floorplan_max_side,
                                        visible=bool(mp.floor_show.value))
        else:
            res = max(extent / 400.0, 0.25)
            self.layers.floor.draw_traversed(self.visited_xy, lo, hi, self.frame, floor_z, res,
                                             self.visit_radius(), visible=bool(mp.floor_show.value))

        yaw0 = float(yaw_from_camera_quat(poses[0, 3:])) if len(poses) else 0.0
        self._sync(lambda: setattr(self.query_panel.start_yaw, "value", round(math.degrees(yaw0) / 5.0) * 5.0))
        if len(poses):
            self.set_start_pose(poses[0])  # a pose the robot really had
        self._configure_heatmap_gui(lo, hi)
        sim_note = (" **Simulated site: embeddings come from a simulated sensor, not a camera.**"
                    if getattr(m, "simulated", False) else "")
        floor = (f"floor plan {plan.shape[1]}×{plan.shape[0]} cells of {plan.resolution:g} m" if plan is not None
                 else "no floor plan (the traversed area is drawn)")
        n_trav = 0 if trav is None else len(trav)
        mp.info.content = (f"{len(poses)} sampled nodes, {len(m.graph.edges)} edges ({how}), {n_trav} traversal "
                           f"points; {floor}; encoder `{getattr(m, 'encoder_id', '?')}`; elevation "
                           f"{elevation:.2f} m; extent {extent:.1f} m.{sim_note}")

    def _draw_other_levels(self) -> None:
        """With ``All levels`` on: every other level of the site at its elevation (stacked)."""
        self.layers.site.clear_levels()
        if not bool(self.map_panel.all_levels.value) or self.site_id is None:
            return
        others = [(lv, self.backend.get_map(self.site_id, lv)) for lv in self._levels(self.site_id) if lv != self.level]
        size = float(self.layers.level.nodes.point_size) if self.layers.level.nodes is not None else 0.3
        self.layers.site.draw_levels(self.frame, others, size)

    def on_all_levels(self, on: bool) -> None:
        with self.lock, self.client.atomic():
            self._draw_other_levels()
        if on and self.site_id is not None and len(self._levels(self.site_id)) > 1:
            self.status.set(f"All levels of **{self.site_id}** stacked by elevation; the start is on **{self.level}**.")

    def visit_radius(self) -> float:
        r = self.config.heatmap_visit_radius_m
        return float(r) if r is not None else float(max(2.0, self.frame.extent / 40.0))

    def _traversal_points(self) -> np.ndarray | None:
        fn = optional_method(self.backend, "traversal_points")
        pts = fn(self.site_id, self.level) if fn is not None else getattr(self.lamp_map, "traversal", None)
        if pts is None:
            return None
        pts = np.asarray(pts, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ViewerError(f"traversal points must be [T, 3], got shape {pts.shape}")
        return pts[:, :3]

    def _edge_segments(self, poses: np.ndarray) -> tuple[np.ndarray, str]:
        graph = self.lamp_map.graph
        polylines = getattr(graph, "polylines", None)
        edges = np.asarray(graph.edges).reshape(-1, 2)
        limit = self.config.max_edge_segments
        if polylines is not None and len(polylines) and count_polyline_segments(polylines) <= limit:
            return polyline_segments(polylines), "traversed polylines"
        if len(edges) > limit:
            keep = np.linspace(0, len(edges) - 1, limit).astype(np.int64)
            return edge_segments(poses[:, :3], edges[keep]), f"{len(keep)} of them drawn straight"
        return edge_segments(poses[:, :3], edges), "drawn straight"

    def _configure_heatmap_gui(self, lo: np.ndarray, hi: np.ndarray) -> None:
        e = self.frame.extent
        res0 = self.config.heatmap_resolution_m or e / 64.0
        step = float(10 ** math.floor(math.log10(max(e / 1000.0, 1e-3))))
        hp = self.heatmap_panel

        def go() -> None:
            r = hp.resolution
            r.min, r.max, r.step = step, max(step * 10, round(e / 10.0, 3)), step
            r.value = float(np.clip(round(res0 / step) * step, r.min, r.max))
            h = hp.height
            h.min, h.max, h.step = float(lo[2]) - 2.0, float(hi[2]) + 2.0, 0.05
            h.value = float(np.clip(round(self.start_plane_z / 0.05) * 0.05, h.min, h.max))
        self._sync(go)

    # ------------------------------------------------------------------ camera
    def _camera_fov_aspect(self) -> tuple[float, float]:
        cam = self.client.camera
        fov = float(getattr(cam, "fov", 0.0) or 0.0) or math.radians(50.0)
        aspect = float(getattr(cam, "aspect", 0.0) or 0.0) or 16 / 9
        return fov, aspect

    def move_camera(self, points_scene: np.ndarray, *, top_down: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Point this browser's camera so ``points_scene [N, 3]`` are all in view."""
        fov, aspect = self._camera_fov_aspect()
        pos, look = fit_camera(points_scene, fov, aspect, top_down=top_down,
                               min_radius=max(2.0, 2 * self.frame.marker))
        cam = self.client.camera
        with self.client.atomic():
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(float(v) for v in pos)
            cam.look_at = tuple(float(v) for v in look)
        self.camera_target = (pos, look)
        return pos, look

    def _level_corners(self) -> np.ndarray:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in self.lamp_map.bounds())
        z = self.frame.origin[2]
        return self.frame.to_scene(np.array([[lo[0], lo[1], z], [hi[0], hi[1], z]]))

    def view_level(self) -> None:
        if self.lamp_map is not None:
            self.move_camera(self._level_corners())

    def view_top_down(self) -> None:
        """The "Top-down" button: straight down on the whole level."""
        if self.lamp_map is None:
            raise ViewerError("no map selected", code="UNKNOWN_SITE")
        self.move_camera(self._level_corners(), top_down=True)

    def result_points(self, response: dict | None = None) -> np.ndarray:
        """World ``[N, 3]``: start, both routes and the goal of ``response`` (default: the last)."""
        response = response or self.last_response
        pts = [] if self.start_pose is None else [self.start_pose[None, :3]]
        if response is not None:
            coarse, fine = path_points(response)
            pts += [coarse, fine, camera_pose_of(response.get("goal") or {}, "/goal")[None, :3]]
        return np.concatenate(pts, 0) if pts else np.zeros((0, 3))

    def fit_to_result(self) -> None:
        """The "Fit to result" button: show start, route and goal of the last search."""
        pts = self.result_points()
        if self.last_response is None or not len(pts):
            raise ViewerError("search first: there is no result to fit", code="NO_RESULT")
        self.move_camera(self.frame.to_scene(pts))

    # ------------------------------------------------------------------ start
    def set_start_pose(self, pose: np.ndarray) -> None:
        """Start pose ``[7]`` (world, camera, xyzw) of this browser's next query."""
        p = np.asarray(pose, dtype=np.float64).reshape(7)
        if not np.all(np.isfinite(p)) or np.linalg.norm(p[3:]) < 1e-9:
            raise ViewerError(f"start pose must be 7 finite numbers with a non-zero quaternion, got {p}",
                              code="BAD_POSE")
        p[3:] /= np.linalg.norm(p[3:])
        with self.lock:
            self.start_pose = p
            self.layers.query.draw_start(self.frame, p)
            yaw = math.degrees(float(yaw_from_camera_quat(p[3:])))
            self.query_panel.start_info.content = (f"Start (blue): x {p[0]:.2f}, y {p[1]:.2f}, z {p[2]:.2f}, "
                                                   f"heading {yaw:.0f}°. Click the floor to move it.")

    def set_start(self, position: np.ndarray, yaw: float | None = None) -> None:
        """Start at world ``position [3]`` looking along ``yaw`` (rad; default: the heading slider)."""
        if yaw is None:
            yaw = math.radians(float(self.query_panel.start_yaw.value))
        q = camera_quat_from_yaw(float(yaw))  # [4] xyzw, horizontal optical axis
        self.set_start_pose(np.concatenate([np.asarray(position, dtype=np.float64).reshape(3), q]))

    def set_start_from_ray(self, ray_origin: np.ndarray, ray_direction: np.ndarray) -> np.ndarray | None:
        """Intersect a click ray (scene coordinates) with the start plane and start there."""
        hit = ray_plane_z(ray_origin, ray_direction, self.start_plane_z - self.frame.origin[2])
        if hit is None:
            return None
        p_world = self.frame.to_world(hit)
        self.set_start(p_world)
        return p_world

    def on_scene_click(self, event: Any) -> None:
        if self.lamp_map is None:
            return
        hit = self.guarded(event, self.set_start_from_ray, np.asarray(event.ray_origin),
                           np.asarray(event.ray_direction))
        if hit is None:
            self.status.set("That click does not hit the floor plane; click on the map.")

    # ------------------------------------------------------------------ query
    def build_request(self, text: str, *, top_k: int | None = None) -> dict:
        """The ``POST /v1/query`` body the search button sends: the start as a REP 103 base_link
        pose with the start camera's heading; ``return_node_scores`` for the node colours."""
        if not isinstance(text, str) or not text.strip():
            raise ViewerError("type a goal (e.g. 'the red fire extinguisher') before searching", code="BAD_GOAL")
        if self.site_id is None or self.start_pose is None:
            raise ViewerError("no map selected", code="UNKNOWN_SITE")
        k = int(top_k if top_k is not None else self.query_panel.top_k.value)
        yaw = float(yaw_from_camera_quat(self.start_pose[3:]))
        pose = np.concatenate([self.start_pose[:3], base_quat_from_yaw(yaw)])  # [7] base_link
        return {"site_id": self.site_id, "goal": {"text": text.strip()},
                "start": {"level_name": self.level, "pose": pose_to_json(pose)},
                "options": {"top_k": k, "return_node_scores": True, "detail": "full"}}  # candidates, full polylines

    def run_query(self, text: str, *, top_k: int | None = None, heatmap: bool | None = None) -> dict:
        """What this browser's Search button does: query, draw the answer in this browser only,
        move its camera onto start, route and goal; returns the response as the backend gave it."""
        request = self.build_request(text, top_k=top_k)
        with self.viewer.live.own_query():
            response = self.backend.query(request)  # never under the lock: it may take a while
        self.viewer.live.mark_own(response.get("query_id"))
        with self.lock:
            if self.backend.get_map(self.site_id, self.level) is not self.lamp_map:
                self.select(self.site_id, self.level)  # the map was replaced meanwhile: redraw it
            sims = self._node_similarities(request, response)
            self.last_request, self.last_response, self.last_text = request, response, request["goal"]["text"]
            self.node_similarities, self.heatmap, self.selected_candidate = sims, None, None
            with self.client.atomic():
                self.layers.heatmap.clear()
                self.layers.query.draw_answer(self.frame, response, self.last_text, self._on_candidate_click,
                                              self.config.label_candidates)
                self.layers.site.draw_route(self.frame, response)  # legs on other levels, lift rides
                self._apply_colors()
            self._update_result(response)
            self.fit_to_result()
        if self.config.heatmap_on_query if heatmap is None else heatmap:
            self.update_heatmap()
        return response

    def on_search(self, event: Any) -> None:
        btn = self.query_panel.search
        btn.disabled = True
        try:
            self.status.set("Searching…")
            t0 = time.perf_counter()
            out = self.guarded(event, self.run_query, self.query_panel.text.value, heatmap=False)
            if out is None:
                return
            t_query = 1e3 * (time.perf_counter() - t0)
            if self.config.heatmap_on_query and optional_method(self.backend, "heatmap") is not None:
                self.status.set(f"Answered in {t_query:.0f} ms; computing the heatmap…")
                t1 = time.perf_counter()
                if self.guarded(event, self.update_heatmap) is None and self.layers.heatmap.image is None:
                    return
                self.status.set(f"Answered in {t_query:.0f} ms (query + drawing); heatmap in "
                                f"{1e3 * (time.perf_counter() - t1):.0f} ms.")
            else:
                self.status.set(f"Answered in {t_query:.0f} ms (query + drawing).")
        finally:
            btn.disabled = False

    def _node_similarities(self, request: dict, response: dict) -> np.ndarray | None:
        k = len(self.lamp_map.graph.poses)
        sims = response.get("node_scores")
        if sims is None:
            sims = (response.get("scores") or {}).get("node_similarities")
        if sims is None:
            fn = optional_method(self.backend, "node_similarities")
            if fn is not None:
                sims = fn(self.site_id, self.level, request["goal"]["text"])
        if sims is None:
            return None
        sims = np.asarray(sims, dtype=np.float64).reshape(-1)
        if len(sims) != k:
            raise ViewerError(f"got {len(sims)} node similarities for {k} sampled nodes")
        return sims

    def _on_candidate_click(self, index: int) -> None:
        self.guarded(None, self.show_candidate, index)

    def show_candidate(self, index: int | None) -> None:
        """Details of candidate ``index`` (0-based rank) in the panel; its marker turns amber."""
        with self.lock:
            cands = (self.last_response or {}).get("candidates") or []
            if index is None or not 0 <= index < len(cands):
                self.selected_candidate = None
                self.layers.query.highlight_candidate(None)
                self.query_panel.candidate_info.content = ""
                return
            c = cands[index]
            p = camera_pose_of(c, f"/candidates/{index}")

            def num(v, fmt):
                return format(v, fmt) if isinstance(v, (int, float)) else "?"

            self.selected_candidate = index
            self.layers.query.highlight_candidate(index)
            self.query_panel.candidate_info.content = (
                f"**Candidate #{index + 1}** (amber): score {num(c.get('score'), '.3f')}, κ "
                f"{num(c.get('kappa'), '.1f')}, yaw {num(c.get('yaw'), '.2f')} rad, node {c.get('node_id', '?')}, "
                f"at x {p[0]:.2f}, y {p[1]:.2f}")
            labels = list(self.query_panel.candidate.options)
            if index < len(labels) - 0 and labels[0] != NONE:
                self._sync(lambda: setattr(self.query_panel.candidate, "value", labels[index]))

    def _update_result(self, response: dict) -> None:
        goal = response.get("goal") or {}
        coarse = response.get("coarse_path") or {}
        fine = response.get("fine_path") or {}
        timing = response.get("timing_ms") or {}

        def num(v, fmt):
            return format(v, fmt) if isinstance(v, (int, float)) else "?"

        cands = response.get("candidates") or []
        t = ", ".join(f"{k} {num(v, '.1f')}" for k, v in timing.items() if isinstance(v, (int, float)))
        lines = [f"**Goal** (crimson) score {num(goal.get('score'), '.3f')}, **κ {num(goal.get('kappa'), '.1f')}**, "
                 f"yaw {num(goal.get('yaw'), '.2f')} rad, level {goal.get('level_name', self.level)}",
                 f"Coarse path (orange) {num(coarse.get('length_m'), '.1f')} m, fine path (magenta) "
                 f"{num(fine.get('length_m'), '.1f')} m",
                 f"{len(cands)} candidates (small grey markers numbered by rank; click one for details)"]
        if t:
            lines.append(f"Timing (ms): {t}")
        self.query_panel.result.content = "  \n".join(lines)
        opts = [f"#{i + 1} score {num(c.get('score'), '.3f')}" for i, c in enumerate(cands)]
        self._sync(lambda: set_options(self.query_panel.candidate, opts, None))
        self.query_panel.candidate_info.content = ""

    # ------------------------------------------------------------------ heatmap
    def on_heatmap_param(self, event: Any) -> None:
        if self.syncing:
            return
        with self.lock:
            self._hm_gen += 1
            gen = self._hm_gen
        with self._hm_lock:  # coalesce slider drags: only the latest request is computed
            if gen != self._hm_gen:
                return
            self.guarded(event, self.update_heatmap)

    def update_heatmap(self, height: float | None = None, resolution: float | None = None) -> Any:
        """(Re)compute the last query's heatmap at ``height`` (world z) and ``resolution`` (m);
        returns its handle, or None (no query, no backend heatmap, or the view changed meanwhile)."""
        hp = self.heatmap_panel
        with self.lock:
            def go() -> None:
                if height is not None:
                    hp.height.value = float(height)
                if resolution is not None:
                    hp.resolution.value = float(resolution)
            self._sync(go)
            fn = optional_method(self.backend, "heatmap")
            if fn is None:
                hp.info.content = "*The backend provides no heatmap.*"
                return None
            if self.last_text is None:
                return None
            key = (self.site_id, self.level, self.last_text, id(self.last_response))
            lo, hi = (np.asarray(b, dtype=np.float64) for b in self.lamp_map.bounds())
            span = np.maximum(hi[:2] - lo[:2], 1e-6)
            res = max(float(hp.resolution.value), float(math.sqrt(span[0] * span[1] / self.config.heatmap_max_cells)))
            z = float(hp.height.value)
            hp.info.content = "*Computing…*"
        hm = fn(key[0], key[1], key[2], z, res)  # many field evaluations: outside the lock
        grid = self._heatmap_grid(hm, res)
        with self.lock:
            if key != (self.site_id, self.level, self.last_text, id(self.last_response)):
                return None  # another level or query is shown now
            self.heatmap = grid
            with self.client.atomic():
                self._apply_colors()
            return self.layers.heatmap.image

    def _heatmap_grid(self, hm: Any, res: float) -> dict:
        xs = np.asarray(_field(hm, "xs"), dtype=np.float64)  # [W]
        ys = np.asarray(_field(hm, "ys"), dtype=np.float64)  # [H]
        sims = np.asarray(_field(hm, "sims"), dtype=np.float32)  # [H, W]
        if sims.shape != (len(ys), len(xs)) or not len(xs) or not len(ys):
            raise ViewerError(f"heatmap sims have shape {sims.shape}, expected (len(ys), len(xs)) = "
                              f"{(len(ys), len(xs))} with at least one cell")
        xs, ys, sims = downsample_grid(xs, ys, sims, self.config.heatmap_max_cells)
        return {"xs": xs, "ys": ys, "sims": sims, "height": float(_field(hm, "height")),
                "resolution": float(xs[1] - xs[0]) if len(xs) > 1 else res}

    def heatmap_cells_mask(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """``[H, W]`` bool: where the heatmap is drawn, per the "Draw over" control."""
        mode = self.heatmap_panel.mask.value
        if mode == "all":
            return np.ones((len(ys), len(xs)), dtype=bool)
        plan = getattr(self.lamp_map, "floorplan", None) if mode == "free_or_visited" else None
        return heatmap_mask(xs, ys, plan=plan, visited_xy=self.visited_xy, radius=self.visit_radius())

    def redraw_heatmap(self) -> None:
        """Opacity or mask changed: redraw from the cached grid (no new field evaluations)."""
        with self.lock:
            if self.heatmap is not None:
                with self.client.atomic():
                    self._apply_colors()

    def _apply_colors(self) -> None:
        """Colour nodes and heatmap by similarity on one viridis range, taken over the nodes and
        the heatmap cells that are drawn (free / visited space)."""
        hm = self.heatmap
        if hm is not None:
            hm["mask"] = self.heatmap_cells_mask(hm["xs"], hm["ys"])
        hm_sims = None if hm is None else np.where(hm["mask"], hm["sims"], np.nan)
        if self.node_similarities is None and hm_sims is None:
            self.color_range = None
            self.layers.level.color_nodes(None)
            self._update_legend()
            return
        lo, hi = C.value_range(self.node_similarities, hm_sims)
        self.color_range = (lo, hi)
        if self.node_similarities is not None:
            self.layers.level.color_nodes(C.viridis(self.node_similarities, lo, hi))  # [K, 3]
        if hm is not None:
            hp = self.heatmap_panel
            self.layers.heatmap.draw(self.frame, hm["xs"], hm["ys"], hm["sims"], hm["mask"], lo, hi,
                                     self.frame.origin[2] - self.frame.lift, float(hp.opacity.value),
                                     self.layers.floor.colors_at,
                                     max_side=self.config.heatmap_max_image_side,
                                     max_upsample=self.config.heatmap_max_upsample, visible=bool(hp.show.value))
            hp.info.content = (f"{hm['sims'].shape[1]}×{hm['sims'].shape[0]} cells of {hm['resolution']:.2f} m at "
                               f"z = {hm['height']:.2f} m; drawn on {int(hm['mask'].sum())} "
                               f"({hp.mask.value.replace('_', ' ')}).")
        self._update_legend()

    def _update_legend(self) -> None:
        rng = self.color_range
        qp = self.query_panel
        qp.colorbar.visible = rng is not None
        if rng is None:
            qp.legend.content = ("*No per-node similarities from the backend: nodes keep their colour.*"
                                 if self.last_response is not None else "")
            return
        what = [w for w, on in (("nodes", self.node_similarities is not None), ("heatmap", self.heatmap is not None))
                if on]
        qp.legend.content = (f"**Cosine similarity** ({' and '.join(what)}, viridis): {rng[0]:.3f} (purple) → "
                             f"{rng[1]:.3f} (yellow)")

    # ------------------------------------------------------------------ live fleet
    def on_live(self, entries: list["LiveEntry"]) -> None:
        """The shared fleet list changed (called on the live worker)."""
        with self.lock:
            newest = entries[0] if entries else None
            follow = bool(self.live_panel.follow.value)
            if follow and newest is not None and newest.seq != self.selected_live and newest.site_id == self.site_id \
                    and newest.level != self.level and newest.level in self._levels(self.site_id):
                self.select(self.site_id, newest.level)  # follow the robot to its level
                return self._follow(newest)
            with self.client.atomic():
                self._draw_live(entries)
            if follow and newest is not None and newest.seq != self.selected_live:
                self._follow(newest)

    def _follow(self, entry: "LiveEntry") -> None:
        if (entry.site_id, entry.level) == (self.site_id, self.level):
            self.select_live(entry.seq)
            self.move_camera(self.frame.to_scene(self._entry_points(entry)))

    def on_follow(self, on: bool) -> None:
        entries = self.viewer.live.snapshot()
        if on and entries:
            self.on_live(entries)

    def _entry_points(self, entry: "LiveEntry") -> np.ndarray:
        coarse, fine = path_points(entry.response)
        return np.concatenate([coarse, fine, camera_pose_of(entry.response.get("goal") or {}, "/goal")[None, :3]], 0)

    def _draw_live(self, entries: list["LiveEntry"]) -> None:
        here = [e for e in entries if (e.site_id, e.level) == (self.site_id, self.level)]
        if self.lamp_map is not None:
            self.layers.live.draw(self.frame, here, self.config.live_routes, self._on_live_click)
            if self.selected_live is not None and not any(e.seq == self.selected_live for e in entries):
                self.selected_live = None
                self.layers.live.select(self.frame, None)
        self._update_live_list(entries)

    def _on_live_click(self, seq: int) -> None:
        self.guarded(None, self.select_live, seq)

    def select_live(self, seq: int | None) -> None:
        """Show fleet query ``seq``: its route and goal highlighted (amber), its details listed."""
        with self.lock:
            entry = None if seq is None else self.viewer.live.find(seq)
            if entry is not None and (entry.site_id, entry.level) != (self.site_id, self.level) \
                    and entry.site_id in [str(s["site_id"]) for s in self.sites] \
                    and entry.level in self._levels(entry.site_id):
                self.select(entry.site_id, entry.level)
            self.selected_live = entry.seq if entry is not None else None
            if self.lamp_map is not None:
                self.layers.live.select(self.frame, entry)
            lp = self.live_panel
            if entry is None:
                lp.details.content = ""
            else:
                g = entry.response.get("goal") or {}
                lp.details.content = (f"**{entry.client_id or 'unnamed client'}** asked `{entry.text}` at "
                                      f"{time.strftime('%H:%M:%S', time.localtime(entry.received))}: goal score "
                                      f"{g.get('score', float('nan')):.3f} on {entry.site_id}/{entry.level} "
                                      f"(route and goal in amber)")
                self._sync(lambda: setattr(lp.entry, "value", entry_label(entry))
                           if entry_label(entry) in lp.entry.options else None)

    def _update_live_list(self, entries: list["LiveEntry"]) -> None:
        lp = self.live_panel
        self._sync(lambda: setattr(lp.live, "value", self.viewer.live.on))
        current = next((entry_label(e) for e in entries if e.seq == self.selected_live), None)
        self._sync(lambda: set_options(lp.entry, [entry_label(e) for e in entries], current))
        if not self.viewer.live.on:
            lp.list.content = "*Live mode is off.*"
            return
        if not entries:
            lp.list.content = "*Waiting for queries to POST /v1/query…*"
            return
        shown = entries[:10]
        rows = []
        for e in shown:
            rgb = "#%02x%02x%02x" % C.client_color(e.client_id, e.seq)
            here = "" if (e.site_id, e.level) == (self.site_id, self.level) else " (other level)"
            rows.append(f"- <span style='color:{rgb}'>●</span> {e.row()}{here}")
        more = len(entries) - len(shown)
        lp.list.content = "\n".join(rows) + (f"\n\n*…and {more} older (keeping the last "
                                             f"{self.viewer.live.keep}); pick any under Show query.*" if more else "")

    # ------------------------------------------------------------------ progress
    def show_progress(self) -> None:
        stage, frac, detail = self.viewer.progress_info()
        self.status.show_progress(stage, frac, detail)
        if stage is not None and not self.sites:
            self.status.set(f"Starting ({stage}): {detail}")
