"""One browser's view: its own site/level, start, query, overlays and GUI (viser's per-client
API), plus its drawing of the shared live fleet.

A ``ClientSession`` is made for each connected browser (``LampViewer`` does it on
``on_client_connect``) and dropped when it disconnects. It owns the site and level shown,
the scene frame, the camera and the status line, and composes three views, each its state,
its panel and its layer: ``query`` (``query_view.py``: start, request, answer),
``similarity`` (``heatmap_view.py``: node colours, heatmap, legend) and ``fleet``
(``fleet_view.py``: the shared live feed). The views see the session as a
``host.SessionHost``; the panels see their view (or the session) as an ``actions`` interface. Scene coordinates are world minus
``frame.origin`` (the level's centre at its elevation), so points stay small for float32
on the GPU even on city-scale sites. Every query goes through ``backend.query`` (the code
path of ``POST /v1/query``) and is drawn as returned.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from lamp_core.errors import LampError
from lamp_core.geometry import yaw_from_camera_quat

from .backend import optional_method
from .errors import ViewerError
from .fleet_view import FleetView
from .heatmap_view import HeatmapView
from .host import Layers
from .layers import SceneFrame
from .panels import MapPanel, StatusPanel, set_options
from .query_view import QueryView
from .scene import (count_polyline_segments, densify_polylines, edge_segments, fit_camera, level_extent,
                    polyline_segments)

if TYPE_CHECKING:  # pragma: no cover
    from .host import ViewerHost

log = logging.getLogger(__name__)

__all__ = ["ClientSession", "Layers", "ViewerError"]


class ClientSession:
    """State, panels and layers of one connected browser (implements ``actions.MapActions``
    and is the views' ``host.SessionHost``)."""

    def __init__(self, viewer: ViewerHost, client: Any) -> None:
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
        self.visited_xy: np.ndarray | None = None  # [T, 2] positions the robot was at
        self.ready = threading.Event()
        """Set once the browser's first view is drawn."""
        self.camera_target: tuple[np.ndarray, np.ndarray] | None = None
        """``(position, look_at)`` (scene coordinates) the viewer last moved this camera to."""

        gui = client.gui
        self.layers = Layers(client.scene)  # handles are made when drawn: no scene message yet
        # The panels in the GUI's order: status, map, query, heatmap, live fleet.
        self.status = StatusPanel(gui, cfg.title)
        self.map_panel = MapPanel(gui, self)
        self.query = QueryView(self, gui)
        self.similarity = HeatmapView(self, gui, self.query.panel.legend, self.query.panel.colorbar)
        self.fleet = FleetView(self, gui)
        client.scene.set_up_direction("+z")
        client.scene.on_click()(self.query.on_scene_click)

    # ------------------------------------------------------------------ the views' state and actions
    # (the names the session has always had: tests, scripts and docs/viewer.md use them)
    query_panel = property(lambda self: self.query.panel)
    start_pose = property(lambda self: self.query.start_pose)
    last_request = property(lambda self: self.query.last_request)
    last_response = property(lambda self: self.query.last_response)
    last_text = property(lambda self: self.query.last_text)
    selected_candidate = property(lambda self: self.query.selected_candidate)
    heatmap_panel = property(lambda self: self.similarity.panel)
    node_similarities = property(lambda self: self.similarity.node_similarities)
    heatmap = property(lambda self: self.similarity.heatmap)
    color_range = property(lambda self: self.similarity.color_range)
    live_panel = property(lambda self: self.fleet.panel)
    selected_live = property(lambda self: self.fleet.selected_live)

    def build_request(self, text: str, *, top_k: int | None = None) -> dict:
        return self.query.build_request(text, top_k=top_k)

    def set_start_pose(self, pose: np.ndarray) -> None:
        self.query.set_start_pose(pose)

    def set_start(self, position: np.ndarray, yaw: float | None = None) -> None:
        self.query.set_start(position, yaw)

    def set_start_from_ray(self, ray_origin: np.ndarray, ray_direction: np.ndarray) -> np.ndarray | None:
        return self.query.set_start_from_ray(ray_origin, ray_direction)

    def on_scene_click(self, event: Any) -> None:
        self.query.on_scene_click(event)

    def result_points(self, response: dict | None = None) -> np.ndarray:
        return self.query.result_points(response)

    def show_candidate(self, index: int | None) -> None:
        self.query.show_candidate(index)

    def _on_candidate_click(self, index: int) -> None:
        self.query.on_candidate_click(index)

    def update_heatmap(self, height: float | None = None, resolution: float | None = None) -> Any:
        """(Re)compute the last query's heatmap (``heatmap_view.HeatmapView.update``)."""
        return self.similarity.update(height, resolution)

    def select_live(self, seq: int | None) -> None:
        self.fleet.select_live(seq)

    def _on_live_click(self, seq: int) -> None:
        self.fleet.on_click(seq)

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

    def levels(self, site_id: str | None) -> list[str]:
        for s in self.sites:
            if str(s["site_id"]) == site_id:
                return [str(lv["level_name"]) for lv in s.get("levels", [])]
        return []

    def resident(self, site_id: str | None, level: str | None) -> bool:
        """False for a level the backend lists as not in memory (``resident: false``: the service
        evicted it under ``LAMP_MAP_MEMORY_MB``; choosing it loads it)."""
        for s in self.sites:
            if str(s["site_id"]) == site_id:
                for lv in s.get("levels", []):
                    if str(lv["level_name"]) == level:
                        return lv.get("resident", True) is not False
        return True

    def sync(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` (which sets control values) with the controls' callbacks muted."""
        self.syncing = True
        try:
            fn()
        finally:
            self.syncing = False

    def _sync_dropdowns(self) -> None:
        def go() -> None:
            ids = [str(s["site_id"]) for s in self.sites]
            set_options(self.map_panel.site, ids, self.site_id)
            set_options(self.map_panel.level, self.levels(self.site_id), self.level)
        self.sync(go)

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
            keep = self.site_id in ids and self.level in self.levels(self.site_id)
            site = self.site_id if keep else ids[0]
            level = self.level if keep else (self.levels(site) or [None])[0]
            replaced = keep and self.backend.get_map(site, level) is not self.lamp_map
            if level is not None and (not keep or replaced):
                self.select(site, level)
            else:
                self._sync_dropdowns()
        return sites

    def on_site_chosen(self, event: Any, site: str) -> None:
        if self.syncing or site not in [str(s["site_id"]) for s in self.sites]:
            return
        levels = self.levels(site)
        if levels:
            self.guarded(event, self.select, site, levels[0])

    def on_level_chosen(self, event: Any, level: str) -> None:
        if self.syncing or self.site_id is None or level == self.level:
            return
        if level in self.levels(self.site_id):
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
            levels = self.levels(site_id)
            if level not in levels:
                raise ViewerError(f"site {site_id!r} has no level {level!r}; levels: {levels}", code="UNKNOWN_LEVEL")
            if not self.resident(site_id, level):  # evicted under the service's memory budget: loads now
                self.status.set(f"Loading **{site_id} / {level}** into memory (not resident: the service's "
                                f"memory budget evicted it)…")
                lamp_map = self.backend.get_map(site_id, level)
                self.sites = list(self.backend.list_sites())
            else:
                lamp_map = self.backend.get_map(site_id, level)
            self.site_id, self.level, self.lamp_map = site_id, level, lamp_map
            self.query.reset()
            self.similarity.reset()
            self.fleet.reset()
            with self.client.atomic():
                self.layers.clear()
                self._draw_level()
                self._draw_other_levels()
                self.fleet.draw(self.viewer.live.snapshot())
            self._sync_dropdowns()
            self.similarity.update_legend()
            self.query.clear_panel()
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
        self.query.show_heading(yaw0)
        if len(poses):
            self.query.set_start_pose(poses[0])  # a pose the robot really had
        self.similarity.configure(lo, hi)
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
        others = [(lv, self.backend.get_map(self.site_id, lv)) for lv in self.levels(self.site_id) if lv != self.level]
        size = float(self.layers.level.nodes.point_size) if self.layers.level.nodes is not None else 0.3
        self.layers.site.draw_levels(self.frame, others, size)

    def on_all_levels(self, on: bool) -> None:
        with self.lock, self.client.atomic():
            self._draw_other_levels()
        if on and self.site_id is not None and len(self.levels(self.site_id)) > 1:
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

    def fit_to_result(self) -> None:
        """The "Fit to result" button: show start, route and goal of the last search."""
        pts = self.query.result_points()
        if self.query.last_response is None or not len(pts):
            raise ViewerError("search first: there is no result to fit", code="NO_RESULT")
        self.move_camera(self.frame.to_scene(pts))

    # ------------------------------------------------------------------ query
    def run_query(self, text: str, *, top_k: int | None = None, heatmap: bool | None = None) -> dict:
        """What this browser's Search button does: query, draw the answer in this browser only,
        move its camera onto start, route and goal; returns the response as the backend gave it."""
        request = self.query.build_request(text, top_k=top_k)
        with self.viewer.live.own_query():
            response = self.backend.query(request)  # never under the lock: it may take a while
        self.viewer.live.mark_own(response.get("query_id"))
        with self.lock:
            if self.backend.get_map(self.site_id, self.level) is not self.lamp_map:
                self.select(self.site_id, self.level)  # the map was replaced meanwhile: redraw it
            sims = self.query.node_similarities(request, response)
            self.query.answered(request, response)
            self.similarity.show_similarities(sims)
            with self.client.atomic():
                self.layers.heatmap.clear()
                self.query.draw_answer(response)
                self.layers.site.draw_route(self.frame, response)  # legs on other levels, lift rides
                self.similarity.apply_colors()
            self.query.update_result(response)
            self.fit_to_result()
        if self.config.heatmap_on_query if heatmap is None else heatmap:
            self.update_heatmap()
        return response

    # ------------------------------------------------------------------ actions.MapActions
    def on_reload(self, event: Any) -> None:
        self.guarded(event, self.refresh_sites)

    def on_fit(self, event: Any) -> None:
        self.guarded(event, self.fit_to_result)

    def on_top_down(self, event: Any) -> None:
        self.guarded(event, self.view_top_down)

    def on_floor_shown(self, event: Any, visible: Any) -> None:
        self.layers.floor.set_visible(visible)

    def on_edges_shown(self, event: Any, visible: Any) -> None:
        self.set_visible(self.layers.level.edges, visible)

    def on_traversal_shown(self, event: Any, visible: Any) -> None:
        self.set_visible(self.layers.level.traversal, visible)

    def on_all_levels_shown(self, event: Any, on: Any) -> None:
        self.guarded(event, self.on_all_levels, on)

    # ------------------------------------------------------------------ progress
    def show_progress(self) -> None:
        stage, frac, detail = self.viewer.progress_info()
        self.status.show_progress(stage, frac, detail)
        if stage is not None and not self.sites:
            self.status.set(f"Starting ({stage}): {detail}")
