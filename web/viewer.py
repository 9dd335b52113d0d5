"""The operators' 3D viewer (viser): one level's map, queries, heatmaps and live queries.

Scene coordinates are world coordinates minus ``scene_origin`` (the centre of the
selected level's bounding box, at its elevation), so points stay small for float32
on the GPU even on city-scale sites; ``to_scene`` / ``to_world`` convert. Every query
goes through ``backend.query`` (the code path of ``POST /v1/query``) and is drawn as
returned: the viewer never changes what the service answers.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from typing import Any, Callable

import numpy as np
import viser

from lamp_core.errors import LampError
from lamp_core.geometry import base_quat_from_yaw, camera_quat_from_yaw, yaw_from_camera_quat

from . import colors as C
from .backend import check_backend, optional_method
from .config import ViewerConfig
from .convert import path_points, pose_of, pose_to_json, response_level, response_site, xyzw_to_wxyz
from .scene import (count_polyline_segments, downsample_grid, edge_segments, heatmap_layout,
                    level_extent, path_segments, polyline_segments, ray_plane_z, upsample_factor)

log = logging.getLogger(__name__)

ROOT = "/lamp"
FRUSTUM_FOV = 0.9  # rad, vertical
FRUSTUM_ASPECT = 4 / 3


class ViewerError(LampError, ValueError):
    """Bad use of the viewer (unknown site or level, empty goal text, ...)."""

    code = "VIEWER_ERROR"


def _field(obj: Any, name: str) -> Any:
    """Attribute or dict key ``name`` of a Heatmap-like object."""
    if isinstance(obj, dict):
        return obj[name]
    return getattr(obj, name)


class LampViewer:
    """A running viewer. Create it with ``start_viewer``.

    ``drawn`` maps registry keys (``"nodes"``, ``"traversal"``, ``"edges"``, ``"start"``,
    ``"goal"``, ``"coarse_path"``, ``"fine_path"``, ``"heatmap"``, ``"candidates/<i>"``,
    ``"candidate_labels/<i>"``, ``"live/<j>/coarse_path"``, ``"live/<j>/fine_path"``,
    ``"live/<j>/goal"``, ``"live/<j>/label"``) to the viser handles currently in the scene;
    ``gui`` maps names to the GUI handles (``"site"``, ``"level"``, ``"text"``, ``"search"``,
    ``"top_k"``, ``"start_yaw"``, ``"heatmap_show"``, ``"heatmap_height"``,
    ``"heatmap_resolution"``, ``"traversal_show"``, ``"edges_show"``, ``"live"``, ...).
    """

    def __init__(self, backend: Any, server: viser.ViserServer, config: ViewerConfig,
                 host: str):
        check_backend(backend)
        self.backend = backend
        self.server = server
        self.config = config
        self.host = host
        self.drawn: dict[str, Any] = {}
        self.gui: dict[str, Any] = {}
        self._lock = threading.RLock()
        self._syncing = False  # set while the viewer itself changes dropdown values
        self._sites: list[dict] = []
        self.site_id: str | None = None
        self.level: str | None = None
        self.lamp_map: Any = None
        self.scene_origin = np.zeros(3)
        self.extent = 1.0
        self.start_plane_z = 0.0
        """World z of the plane clicks are intersected with (median node height)."""
        self.start_pose: np.ndarray | None = None  # [7] world, xyzw
        self.last_request: dict | None = None
        self.last_response: dict | None = None
        self.last_text: str | None = None
        self.node_similarities: np.ndarray | None = None  # [K]
        self.heatmap: dict | None = None  # {"xs", "ys", "sims", "height", "resolution"}
        self.color_range: tuple[float, float] | None = None
        self.live_queries: collections.deque = collections.deque(maxlen=config.live_keep)
        self._unsubscribe: Callable[[], None] | None = None
        self._own_lock = threading.Lock()
        self._own_query_threads: set[int] = set()
        self._live_inbox: queue.Queue = queue.Queue()
        self._live_worker: threading.Thread | None = None
        self._live_pending = 0  # entries put in the inbox and not yet drawn
        self._own_query_ids: collections.deque = collections.deque(maxlen=64)
        self._hm_gen = 0
        self._hm_lock = threading.Lock()
        self._stopped = False

        server.gui.configure_theme(show_share_button=False, control_width="medium")
        # No share tunnels to an outside host, even if a client asks without the button.
        server.request_share_url = lambda *a, **k: None  # type: ignore[method-assign]
        server.scene.set_up_direction("+z")
        self._build_gui()
        self.server.scene.on_click()(self._on_scene_click)
        self.refresh_sites()
        if config.live_on_start:
            self.set_live(True)

    # ------------------------------------------------------------------ public
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("", "0.0.0.0", "::") else self.host
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    def stop(self) -> None:
        """Unsubscribe from live queries and stop the server (frees the port)."""
        if self._stopped:
            return
        self._stopped = True
        self.set_live(False)
        if self._live_worker is not None:
            self._live_inbox.put(None)
            self._live_worker.join(timeout=5.0)
            self._live_worker = None
        self.server.stop()

    def handle(self, key: str) -> Any:
        """The drawn handle registered under ``key`` (KeyError naming what exists)."""
        with self._lock:
            if key not in self.drawn:
                raise KeyError(f"nothing drawn under {key!r}; drawn: {sorted(self.drawn)}")
            return self.drawn[key]

    def to_scene(self, p_world: np.ndarray) -> np.ndarray:
        """World positions ``[..., 3]`` -> scene positions."""
        return np.asarray(p_world, dtype=np.float64) - self.scene_origin

    def to_world(self, p_scene: np.ndarray) -> np.ndarray:
        return np.asarray(p_scene, dtype=np.float64) + self.scene_origin

    def refresh_sites(self) -> list[dict]:
        """Re-read ``backend.list_sites()``; keeps the selection if it still exists."""
        sites = list(self.backend.list_sites())
        with self._lock:
            self._sites = sites
            ids = [str(s["site_id"]) for s in sites]
            if not ids:
                self._set_status("No maps are loaded. Import a map bundle, then press *Reload sites*.")
                self._sync_dropdowns()
                return sites
            keep = self.site_id in ids and self.level in self._levels(self.site_id)
            site = self.site_id if keep else ids[0]
            level = self.level if keep else (self._levels(site) or [None])[0]
            # A replaced map (new version of the shown level) is redrawn too.
            replaced = keep and self.backend.get_map(site, level) is not self.lamp_map
            if level is not None and (not keep or replaced):
                self.select(site, level)
            else:
                self._sync_dropdowns()
        return sites

    def select(self, site_id: str, level: str) -> None:
        """Show ``level`` of ``site_id``: nodes, traversal, edges; clears earlier query drawings."""
        with self._lock:
            ids = [str(s["site_id"]) for s in self._sites]
            if site_id not in ids:
                self._sites = list(self.backend.list_sites())
                ids = [str(s["site_id"]) for s in self._sites]
            if site_id not in ids:
                raise ViewerError(f"unknown site {site_id!r}; known sites: {ids}", code="UNKNOWN_SITE")
            levels = self._levels(site_id)
            if level not in levels:
                raise ViewerError(f"site {site_id!r} has no level {level!r}; levels: {levels}",
                                  code="UNKNOWN_LEVEL")
            lamp_map = self.backend.get_map(site_id, level)
            self.site_id, self.level, self.lamp_map = site_id, level, lamp_map
            self.last_request = self.last_response = self.last_text = None
            self.node_similarities = None
            self.heatmap = None
            self.color_range = None
            with self.server.atomic():
                self._remove_prefix("")
                self._draw_level()
                self._draw_live()
            self._sync_dropdowns()
            self._update_legend()
            self.gui["result"].content = "*No query yet.*"
            self._set_status(f"Showing **{site_id} / {level}**. Click the floor to move the start.")

    def set_start_pose(self, pose: np.ndarray) -> None:
        """Start pose ``[7]`` (world, xyzw) of the next query; redraws its frustum."""
        p = np.asarray(pose, dtype=np.float64).reshape(7)
        if not np.all(np.isfinite(p)) or np.linalg.norm(p[3:]) < 1e-9:
            raise ViewerError(f"start pose must be 7 finite numbers with a non-zero quaternion, got {p}",
                              code="BAD_POSE")
        p[3:] /= np.linalg.norm(p[3:])
        with self._lock:
            self.start_pose = p
            self._draw_frustum("start", p, C.START_COLOR, self._frustum_scale())
            self._update_start_text()

    def set_start(self, position: np.ndarray, yaw: float | None = None) -> None:
        """Start at world ``position [3]`` looking along ``yaw`` (rad; default: the yaw slider)."""
        if yaw is None:
            yaw = math.radians(float(self.gui["start_yaw"].value))
        q = camera_quat_from_yaw(float(yaw))  # [4] xyzw, horizontal optical axis
        self.set_start_pose(np.concatenate([np.asarray(position, dtype=np.float64).reshape(3), q]))

    def set_start_from_ray(self, ray_origin: np.ndarray, ray_direction: np.ndarray) -> np.ndarray | None:
        """Intersect a click ray (scene coordinates) with the start plane and start there.
        Returns the world position, or None when the ray misses the plane."""
        hit = ray_plane_z(ray_origin, ray_direction, self.start_plane_z - self.scene_origin[2])
        if hit is None:
            return None
        p_world = self.to_world(hit)
        self.set_start(p_world)
        return p_world

    def build_request(self, text: str, *, top_k: int | None = None) -> dict:
        """The ``POST /v1/query`` body the search button sends.

        The start orientation is sent as a REP 103 base_link quaternion (x forward, z up)
        with the heading of the start camera, the service's default ``orientation_frame``.
        ``options.return_node_scores`` asks for every node's cosine (node colours)."""
        if not isinstance(text, str) or not text.strip():
            raise ViewerError("type a goal (e.g. 'the red fire extinguisher') before searching",
                              code="BAD_GOAL")
        if self.site_id is None or self.start_pose is None:
            raise ViewerError("no map selected", code="UNKNOWN_SITE")
        k = int(top_k if top_k is not None else self.gui["top_k"].value)
        yaw = float(yaw_from_camera_quat(self.start_pose[3:]))
        pose = np.concatenate([self.start_pose[:3], base_quat_from_yaw(yaw)])  # [7] base_link
        return {"site_id": self.site_id, "goal": {"text": text.strip()},
                "start": {"level_name": self.level, "pose": pose_to_json(pose)},
                "options": {"top_k": k, "return_node_scores": True}}

    def run_query(self, text: str, *, top_k: int | None = None, heatmap: bool | None = None) -> dict:
        """What the search button does: query the backend, draw the answer, return it
        (the response dict exactly as the backend returned it). ``heatmap`` (default
        ``config.heatmap_on_query``) also computes and draws the similarity heatmap
        before returning; the button draws the answer first and the heatmap after it."""
        request = self.build_request(text, top_k=top_k)
        me = threading.get_ident()
        with self._own_lock:
            self._own_query_threads.add(me)
        try:
            response = self.backend.query(request)  # never under self._lock: it may take a while
        finally:
            with self._own_lock:
                self._own_query_threads.discard(me)
        with self._lock:
            if response.get("query_id") is not None:
                self._own_query_ids.append(response["query_id"])
                self._drop_live(response["query_id"])
            if self.backend.get_map(self.site_id, self.level) is not self.lamp_map:
                self.select(self.site_id, self.level)  # the map was replaced meanwhile: redraw it
            sims = self._node_similarities(request, response)
            self.last_request, self.last_response, self.last_text = request, response, request["goal"]["text"]
            self.node_similarities = sims
            self.heatmap = None
            with self.server.atomic():
                self._remove("heatmap")
                self._draw_query(response)
                self._apply_colors()
            self._update_result(response)
        if self.config.heatmap_on_query if heatmap is None else heatmap:
            self.update_heatmap()
        return response

    def update_heatmap(self, height: float | None = None, resolution: float | None = None) -> Any:
        """(Re)compute the heatmap of the last query at ``height`` (world z, m; default the
        slider) and ``resolution`` (m per cell; default the slider). Returns its handle, or
        None when there is no query yet, the backend has no heatmap, or the selection
        changed while it was computed (then it is dropped)."""
        with self._lock:
            self._syncing = True  # setting the sliders must not start a second computation
            try:
                if height is not None:
                    self.gui["heatmap_height"].value = float(height)
                if resolution is not None:
                    self.gui["heatmap_resolution"].value = float(resolution)
            finally:
                self._syncing = False
            fn = optional_method(self.backend, "heatmap")
            if fn is None:
                self.gui["heatmap_info"].content = "*The backend provides no heatmap.*"
                return None
            if self.last_text is None:
                return None
            key = (self.site_id, self.level, self.last_text, id(self.last_response))
            res = float(self.gui["heatmap_resolution"].value)
            lo, hi = (np.asarray(b, dtype=np.float64) for b in self.lamp_map.bounds())
            span = np.maximum(hi[:2] - lo[:2], 1e-6)
            res = max(res, float(math.sqrt(span[0] * span[1] / self.config.heatmap_max_cells)))
            z = float(self.gui["heatmap_height"].value)
            self.gui["heatmap_info"].content = "*Computing…*"
        hm = fn(key[0], key[1], key[2], z, res)  # many field evaluations: outside the lock
        grid = self._heatmap_grid(hm, res)
        with self._lock:
            if key != (self.site_id, self.level, self.last_text, id(self.last_response)):
                return None  # another level or query is shown now
            self.heatmap = grid
            self.gui["heatmap_info"].content = (
                f"{grid['sims'].shape[1]}×{grid['sims'].shape[0]} cells of {grid['resolution']:.2f} m "
                f"at z = {grid['height']:.2f} m.")
            with self.server.atomic():
                self._apply_colors()
            return self.drawn.get("heatmap")

    def set_live(self, enabled: bool) -> None:
        """Subscribe to (or leave) the backend's live query stream."""
        with self._lock:
            if enabled and self._unsubscribe is None:
                if self._live_worker is None:
                    self._live_worker = threading.Thread(target=self._live_loop, name="lamp-viewer-live",
                                                         daemon=True)
                    self._live_worker.start()
                self._unsubscribe = self.backend.subscribe(self._on_live_query)
            elif not enabled and self._unsubscribe is not None:
                try:
                    self._unsubscribe()
                finally:
                    self._unsubscribe = None
                self.live_queries.clear()
                self._draw_live()
            if "live" in self.gui and self.gui["live"].value != enabled:
                self._syncing = True
                try:
                    self.gui["live"].value = enabled
                finally:
                    self._syncing = False
            self._update_live_text()

    @property
    def live(self) -> bool:
        return self._unsubscribe is not None

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        g = self.server.gui
        cfg = self.config
        g.add_markdown(f"### {cfg.title}")
        self.gui["status"] = g.add_markdown("Starting…")
        with g.add_folder("Map"):
            self.gui["site"] = g.add_dropdown("Site", ("(none)",))
            self.gui["level"] = g.add_dropdown("Level", ("(none)",))
            self.gui["reload"] = g.add_button("Reload sites", icon=viser.Icon.REFRESH)
            self.gui["edges_show"] = g.add_checkbox("Show edges", True)
            self.gui["traversal_show"] = g.add_checkbox("Show full traversal", True)
            self.gui["map_info"] = g.add_markdown("")
        with g.add_folder("Query"):
            self.gui["text"] = g.add_text("Goal", "", hint="What to look for, e.g. 'a red fire extinguisher'")
            self.gui["search"] = g.add_button("Search", icon=viser.Icon.SEARCH)
            self.gui["top_k"] = g.add_slider("Top-k candidates", 1, 20, 1, cfg.top_k)
            self.gui["start_yaw"] = g.add_slider("Start heading (deg)", -180.0, 180.0, 5.0,
                                                 float(cfg.start_yaw_deg))
            self.gui["start_info"] = g.add_markdown("")
            self.gui["result"] = g.add_markdown("*No query yet.*")
            self.gui["legend"] = g.add_markdown("")
            self.gui["colorbar"] = g.add_image(C.colorbar(256, 14), label="similarity", format="png")
        with g.add_folder("Heatmap"):
            self.gui["heatmap_show"] = g.add_checkbox("Show heatmap", True)
            self.gui["heatmap_height"] = g.add_slider("Height z (m)", -10.0, 10.0, 0.05, 0.0)
            self.gui["heatmap_resolution"] = g.add_slider("Cell size (m)", 0.1, 10.0, 0.1, 1.0)
            self.gui["heatmap_info"] = g.add_markdown("")
        with g.add_folder("Live queries"):
            self.gui["live"] = g.add_checkbox("Live mode", False,
                                              hint="Draw queries other clients send to POST /v1/query")
            self.gui["live_info"] = g.add_markdown("")
        self.gui["colorbar"].visible = False

        self.gui["site"].on_update(self._on_site_changed)
        self.gui["level"].on_update(self._on_level_changed)
        self.gui["reload"].on_click(lambda ev: self._guarded(ev, self.refresh_sites))
        self.gui["edges_show"].on_update(lambda ev: self._set_visible("edges", ev.target.value))
        self.gui["traversal_show"].on_update(lambda ev: self._set_visible("traversal", ev.target.value))
        self.gui["search"].on_click(self._on_search)
        self.gui["start_yaw"].on_update(self._on_yaw_changed)
        self.gui["heatmap_show"].on_update(lambda ev: self._set_visible("heatmap", ev.target.value))
        self.gui["heatmap_height"].on_update(self._on_heatmap_param)
        self.gui["heatmap_resolution"].on_update(self._on_heatmap_param)
        self.gui["live"].on_update(self._on_live_toggled)

    def _guarded(self, event: Any, fn: Callable, *args, **kwargs) -> Any:
        """Run a GUI action; show errors in the status line (and as a notification)."""
        try:
            return fn(*args, **kwargs)
        except LampError as e:
            self._report_error(event, f"{getattr(e, 'code', 'ERROR')}: {e}")
        except Exception as e:  # noqa: BLE001 - the GUI must survive a failing backend
            log.exception("viewer action failed")
            self._report_error(event, f"{type(e).__name__}: {e}")
        return None

    def _report_error(self, event: Any, message: str) -> None:
        self._set_status(f"**Error** — {message}")
        client = getattr(event, "client", None)
        if client is not None:
            try:
                client.add_notification("LAMP viewer", message, color="red", auto_close_seconds=8.0)
            except Exception:  # noqa: BLE001 - a notification is best effort
                pass

    def _on_search(self, event: Any) -> None:
        btn = self.gui["search"]
        btn.disabled = True
        try:
            self._set_status("Searching…")
            t0 = time.perf_counter()
            out = self._guarded(event, self.run_query, self.gui["text"].value, heatmap=False)
            if out is None:
                return
            t_query = 1e3 * (time.perf_counter() - t0)
            if self.config.heatmap_on_query and optional_method(self.backend, "heatmap") is not None:
                # The answer is on screen already; the heatmap (many field evaluations) follows.
                self._set_status(f"Answered in {t_query:.0f} ms; computing the heatmap…")
                t1 = time.perf_counter()
                if self._guarded(event, self.update_heatmap) is None and "heatmap" not in self.drawn:
                    return
                self._set_status(f"Answered in {t_query:.0f} ms (query + drawing); heatmap in "
                                 f"{1e3 * (time.perf_counter() - t1):.0f} ms.")
            else:
                self._set_status(f"Answered in {t_query:.0f} ms (query + drawing).")
        finally:
            btn.disabled = False

    def _on_site_changed(self, event: Any) -> None:
        if self._syncing or event.target.value not in [s["site_id"] for s in self._sites]:
            return
        site = event.target.value
        levels = self._levels(site)
        if levels:
            self._guarded(event, self.select, site, levels[0])

    def _on_level_changed(self, event: Any) -> None:
        if self._syncing or self.site_id is None:
            return
        if event.target.value in self._levels(self.site_id) and event.target.value != self.level:
            self._guarded(event, self.select, self.site_id, event.target.value)

    def _on_yaw_changed(self, event: Any) -> None:
        if self._syncing or self.start_pose is None:
            return
        self._guarded(event, self.set_start, self.start_pose[:3], math.radians(float(event.target.value)))

    def _on_heatmap_param(self, event: Any) -> None:
        if self._syncing:
            return
        with self._lock:
            self._hm_gen += 1
            gen = self._hm_gen
        with self._hm_lock:  # coalesce slider drags: only the latest request is computed
            if gen != self._hm_gen:
                return
            self._guarded(event, self.update_heatmap)

    def _on_live_toggled(self, event: Any) -> None:
        if not self._syncing:
            self._guarded(event, self.set_live, bool(event.target.value))

    def _on_scene_click(self, event: Any) -> None:
        if self.lamp_map is None:
            return
        hit = self._guarded(event, self.set_start_from_ray, np.asarray(event.ray_origin),
                            np.asarray(event.ray_direction))
        if hit is None:
            self._set_status("That click does not hit the floor plane; click on the map.")

    def _set_status(self, text: str) -> None:
        if "status" in self.gui:
            self.gui["status"].content = text

    def _levels(self, site_id: str) -> list[str]:
        for s in self._sites:
            if str(s["site_id"]) == site_id:
                return [str(lv["level_name"]) for lv in s.get("levels", [])]
        return []

    def _sync_dropdowns(self) -> None:
        self._syncing = True
        try:
            ids = [str(s["site_id"]) for s in self._sites] or ["(none)"]
            self.gui["site"].options = tuple(ids)
            if self.site_id in ids:
                self.gui["site"].value = self.site_id
            levels = (self._levels(self.site_id) if self.site_id else []) or ["(none)"]
            self.gui["level"].options = tuple(levels)
            if self.level in levels:
                self.gui["level"].value = self.level
        finally:
            self._syncing = False

    def _set_visible(self, key: str, visible: bool) -> None:
        h = self.drawn.get(key)
        if h is not None:
            h.visible = bool(visible)

    # ------------------------------------------------------------------ scene
    def _add(self, key: str, fn: Callable, *args, **kwargs) -> Any:
        h = fn(f"{ROOT}/{key}", *args, **kwargs)
        self.drawn[key] = h
        return h

    def _remove(self, key: str) -> None:
        h = self.drawn.pop(key, None)
        if h is not None:
            h.remove()

    def _remove_prefix(self, prefix: str) -> None:
        for key in [k for k in self.drawn if k.startswith(prefix)]:
            self._remove(key)

    def _frustum_scale(self) -> float:
        if self.config.frustum_scale is not None:
            return float(self.config.frustum_scale)
        return float(np.clip(self.extent / 40.0, 0.3, 8.0))

    def _draw_level(self) -> None:
        m = self.lamp_map
        graph = m.graph
        poses = np.asarray(graph.poses, dtype=np.float64)  # [K, 7]
        lo, hi = (np.asarray(b, dtype=np.float64) for b in m.bounds())
        elevation = float(getattr(m, "elevation", 0.0))
        self.scene_origin = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, elevation])
        self.extent = level_extent(lo, hi)
        self.start_plane_z = float(np.median(poses[:, 2])) if len(poses) else elevation
        if self.config.point_size is not None:
            point_size = float(self.config.point_size)
        else:  # about half the mean node spacing, within [extent/500, extent/80]
            spacing = math.sqrt(max(float(np.prod(np.maximum(hi[:2] - lo[:2], 1.0))), 1.0) / max(len(poses), 1))
            point_size = float(np.clip(0.5 * spacing, self.extent / 500.0, self.extent / 80.0))
        sc = self.scene

        pts = self.to_scene(poses[:, :3]).astype(np.float32)  # [K, 3]
        node_colors = np.tile(np.array(C.NODE_COLOR, np.uint8), (len(pts), 1))  # [K, 3]
        self._add("nodes", sc.add_point_cloud, pts, node_colors, point_size=point_size,
                  point_shape="circle", precision="float32", point_shading="flat")

        trav = self._traversal_points()
        if trav is not None and len(trav):
            self._add("traversal", sc.add_point_cloud, self.to_scene(trav).astype(np.float32),
                      np.tile(np.array(C.TRAVERSAL_COLOR, np.uint8), (len(trav), 1)),
                      point_size=point_size * 0.4, point_shape="circle", precision="float32",
                      point_shading="flat", visible=bool(self.gui["traversal_show"].value))
        self.gui["traversal_show"].disabled = trav is None or not len(trav)

        segs, how = self._edge_segments(poses)
        if len(segs):
            self._add("edges", sc.add_line_segments, self.to_scene(segs).astype(np.float32),
                      colors=C.EDGE_COLOR, thickness=1.5, thickness_units="screen",
                      visible=bool(self.gui["edges_show"].value))

        # Start: the first sampled node's pose (a pose the robot really had).
        yaw0 = float(yaw_from_camera_quat(poses[0, 3:])) if len(poses) else 0.0
        self._syncing = True
        try:
            self.gui["start_yaw"].value = round(math.degrees(yaw0) / 5.0) * 5.0
        finally:
            self._syncing = False
        if len(poses):
            self.set_start_pose(poses[0])
        self._configure_heatmap_gui(lo, hi)

        sim_note = (" **Simulated site: embeddings come from a simulated sensor, not a camera.**"
                    if getattr(m, "simulated", False) else "")
        n_trav = 0 if trav is None else len(trav)
        self.gui["map_info"].content = (
            f"{len(poses)} sampled nodes, {len(graph.edges)} edges ({how}), "
            f"{n_trav} traversal points; encoder `{getattr(m, 'encoder_id', '?')}`; "
            f"elevation {elevation:.2f} m; extent {self.extent:.1f} m.{sim_note}")

        # Camera: oblique view of the whole level.
        e = self.extent
        cam_pos = (-0.1 * e, -1.05 * e, 0.9 * e)
        self.server.initial_camera.position = cam_pos
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        for client in self.server.get_clients().values():
            try:
                with client.atomic():
                    client.camera.position = cam_pos
                    client.camera.look_at = (0.0, 0.0, 0.0)
                    client.camera.up_direction = (0.0, 0.0, 1.0)
            except Exception:  # noqa: BLE001 - a client may be disconnecting
                log.debug("could not move the camera of client %s", client.client_id, exc_info=True)

    @property
    def scene(self):
        return self.server.scene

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
        if polylines is not None and len(polylines) and \
                count_polyline_segments(polylines) <= self.config.max_edge_segments:
            return polyline_segments(polylines), "traversed polylines"
        if len(edges) > self.config.max_edge_segments:
            keep = np.linspace(0, len(edges) - 1, self.config.max_edge_segments).astype(np.int64)
            return edge_segments(poses[:, :3], edges[keep]), f"{len(keep)} of them drawn straight"
        return edge_segments(poses[:, :3], edges), "drawn straight"

    def _configure_heatmap_gui(self, lo: np.ndarray, hi: np.ndarray) -> None:
        e = self.extent
        res0 = self.config.heatmap_resolution_m or e / 64.0
        step = float(10 ** math.floor(math.log10(max(e / 1000.0, 1e-3))))
        self._syncing = True
        try:
            r = self.gui["heatmap_resolution"]
            r.min, r.max, r.step = step, max(step * 10, round(e / 10.0, 3)), step
            r.value = float(np.clip(round(res0 / step) * step, r.min, r.max))
            h = self.gui["heatmap_height"]
            h.min, h.max = float(lo[2]) - 2.0, float(hi[2]) + 2.0
            h.step = 0.05
            h.value = float(np.clip(round(self.start_plane_z / 0.05) * 0.05, h.min, h.max))
        finally:
            self._syncing = False

    def _draw_frustum(self, key: str, pose: np.ndarray, color, scale: float) -> Any:
        p = np.asarray(pose, dtype=np.float64)
        return self._add(key, self.scene.add_camera_frustum, FRUSTUM_FOV, FRUSTUM_ASPECT, scale=scale,
                         color=color, thickness=2.5, thickness_units="screen",
                         wxyz=xyzw_to_wxyz(p[3:7]), position=self.to_scene(p[:3]))

    def _draw_path(self, key: str, points: np.ndarray, color, thickness: float) -> None:
        segs = path_segments(points)  # [P-1, 2, 3]
        if len(segs) == 0:
            self._remove(key)
            return
        self._add(key, self.scene.add_line_segments, self.to_scene(segs).astype(np.float32),
                  colors=color, thickness=thickness, thickness_units="screen")

    def _draw_query(self, response: dict) -> None:
        coarse, fine = path_points(response)
        self._draw_path("coarse_path", coarse, C.COARSE_PATH_COLOR, 5.0)
        self._draw_path("fine_path", fine, C.FINE_PATH_COLOR, 4.0)
        goal = response.get("goal") or {}
        self._draw_frustum("goal", pose_of(goal, "/goal"), C.GOAL_COLOR,
                           self._frustum_scale())
        self._remove_prefix("candidates/")
        self._remove_prefix("candidate_labels/")
        for i, cand in enumerate(response.get("candidates") or []):
            pose = pose_of(cand, f"/candidates/{i}")
            self._draw_frustum(f"candidates/{i}", pose, C.CANDIDATE_COLOR, 0.5 * self._frustum_scale())
            score = cand.get("score")
            kappa = cand.get("kappa")
            text = f"#{i + 1} {score:.3f}" if isinstance(score, (int, float)) else f"#{i + 1}"
            if isinstance(kappa, (int, float)):
                text += f" (κ {kappa:.0f})"
            self._add(f"candidate_labels/{i}", self.scene.add_label, text,
                      position=self.to_scene(pose[:3]) + np.array([0.0, 0.0, 0.3 * self._frustum_scale()]),
                      font_screen_scale=0.8, anchor="bottom-center")

    def _node_similarities(self, request: dict, response: dict) -> np.ndarray | None:
        """Per-node cosines from the response (``node_scores``, or ``scores.node_similarities``),
        else from the backend's optional ``node_similarities``; None when neither has them."""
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

    def _heatmap_grid(self, hm: Any, res: float) -> dict:
        """A backend Heatmap (object or dict) -> validated, downsampled grid dict."""
        xs = np.asarray(_field(hm, "xs"), dtype=np.float64)  # [W]
        ys = np.asarray(_field(hm, "ys"), dtype=np.float64)  # [H]
        sims = np.asarray(_field(hm, "sims"), dtype=np.float32)  # [H, W]
        if sims.shape != (len(ys), len(xs)) or not len(xs) or not len(ys):
            raise ViewerError(f"heatmap sims have shape {sims.shape}, expected (len(ys), len(xs)) = "
                              f"{(len(ys), len(xs))} with at least one cell")
        xs, ys, sims = downsample_grid(xs, ys, sims, self.config.heatmap_max_cells)
        return {"xs": xs, "ys": ys, "sims": sims, "height": float(_field(hm, "height")),
                "resolution": float(xs[1] - xs[0]) if len(xs) > 1 else res}

    def _heatmap_drop(self) -> float:
        """How far (m) below its evaluation height the heatmap plane is drawn, so nodes and
        paths at that height are not hidden in it (depth fighting)."""
        return float(max(0.05, self.extent / 400.0))

    def _draw_heatmap(self, lo: float, hi: float) -> None:
        hm = self.heatmap
        up = upsample_factor(hm["sims"].shape, self.config.heatmap_max_image_side,
                             self.config.heatmap_max_upsample)
        img = C.heatmap_image(hm["sims"], lo, hi, up)  # [H*u, W*u, 4]
        centre, w, h = heatmap_layout(hm["xs"], hm["ys"], hm["height"] - self._heatmap_drop())
        self._add("heatmap", self.scene.add_image, img, w, h, format="png",
                  position=self.to_scene(centre), cast_shadow=False, receive_shadow=False,
                  visible=bool(self.gui["heatmap_show"].value))

    def _apply_colors(self) -> None:
        """Colour nodes and heatmap by similarity on one shared viridis range."""
        hm_sims = None if self.heatmap is None else self.heatmap["sims"]
        if self.node_similarities is None and hm_sims is None:
            self.color_range = None
            self._update_legend()
            return
        lo, hi = C.value_range(self.node_similarities, hm_sims)
        self.color_range = (lo, hi)
        if self.node_similarities is not None:
            # In place: only the colours travel to the browser.
            self.drawn["nodes"].colors = C.viridis(self.node_similarities, lo, hi)  # [K, 3]
        if hm_sims is not None:
            self._draw_heatmap(lo, hi)
        self._update_legend()

    def _update_legend(self) -> None:
        rng = self.color_range
        self.gui["colorbar"].visible = rng is not None
        if rng is None:
            note = ""
            if self.last_response is not None:
                note = "*No per-node similarities from the backend: nodes keep their colour.*"
            self.gui["legend"].content = note
            return
        what = []
        if self.node_similarities is not None:
            what.append("nodes")
        if self.heatmap is not None:
            what.append("heatmap")
        self.gui["legend"].content = (f"**Cosine similarity** ({' and '.join(what)}, viridis): "
                                      f"{rng[0]:.3f} (purple) → {rng[1]:.3f} (yellow)")

    def _update_start_text(self) -> None:
        p = self.start_pose
        yaw = math.degrees(float(yaw_from_camera_quat(p[3:])))
        self.gui["start_info"].content = (f"Start (blue): x {p[0]:.2f}, y {p[1]:.2f}, z {p[2]:.2f}, "
                                          f"heading {yaw:.0f}°. Click the floor to move it.")

    def _update_result(self, response: dict) -> None:
        goal = response.get("goal") or {}
        coarse = response.get("coarse_path") or {}
        fine = response.get("fine_path") or {}
        timing = response.get("timing_ms") or {}

        def num(v, fmt):
            return format(v, fmt) if isinstance(v, (int, float)) else "?"

        t = ", ".join(f"{k} {num(v, '.1f')}" for k, v in timing.items())
        lines = [f"**Goal** (crimson) score {num(goal.get('score'), '.3f')}, "
                 f"**κ {num(goal.get('kappa'), '.1f')}**, yaw {num(goal.get('yaw'), '.2f')} rad, "
                 f"level {goal.get('level_name', self.level)}",
                 f"Coarse path (orange) {num(coarse.get('length_m'), '.1f')} m, "
                 f"fine path (magenta) {num(fine.get('length_m'), '.1f')} m",
                 f"{len(response.get('candidates') or [])} candidates (grey, labelled #rank score)"]
        if t:
            lines.append(f"Timing (ms): {t}")
        self.gui["result"].content = "  \n".join(lines)

    # ------------------------------------------------------------------ live
    def _on_live_query(self, request: dict, response: dict) -> None:
        """Subscriber callback, called on the service's thread: filter and hand over to the
        live worker, so the service's answer is never delayed, changed or failed by drawing."""
        try:
            with self._own_lock:
                if threading.get_ident() in self._own_query_threads:
                    return  # the viewer's own query, drawn by run_query
            if not isinstance(response, dict) or "goal" not in response:
                return
            if response.get("query_id") is not None and response["query_id"] in self._own_query_ids:
                return
            with self._own_lock:
                self._live_pending += 1
            self._live_inbox.put((request, response, time.time()))
        except Exception:  # noqa: BLE001 - never raise into the service
            log.exception("viewer could not take a live query")

    def _live_loop(self) -> None:
        while True:
            item = self._live_inbox.get()
            if item is None:
                return
            request, response, received = item
            try:
                entry = {"request": request, "response": response, "received": received,
                         "site_id": response_site(request, response),
                         "level": response_level(request, response),
                         "query_id": response.get("query_id")}
                with self._lock:
                    if self._unsubscribe is not None and not (
                            entry["query_id"] is not None and entry["query_id"] in self._own_query_ids):
                        self.live_queries.appendleft(entry)
                        with self.server.atomic():
                            self._draw_live()
                        self._update_live_text()
            except Exception:  # noqa: BLE001 - one bad answer must not stop live mode
                log.exception("viewer could not draw a live query")
            finally:
                with self._own_lock:
                    self._live_pending -= 1

    def wait_live(self, timeout: float = 5.0) -> bool:
        """Block until every live query received so far is drawn (True) or ``timeout`` s pass."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._own_lock:
                if self._live_pending <= 0:
                    return True
            time.sleep(0.01)
        return False

    def _drop_live(self, query_id: Any) -> None:
        kept = [e for e in self.live_queries if e["query_id"] != query_id]
        if len(kept) != len(self.live_queries):
            self.live_queries.clear()
            self.live_queries.extend(kept)
            self._draw_live()
            self._update_live_text()

    def _draw_live(self) -> None:
        self._remove_prefix("live/")
        if self.lamp_map is None:
            return
        scale = 0.8 * self._frustum_scale()
        for j, e in enumerate(self.live_queries):
            if e["site_id"] != self.site_id or e["level"] != self.level:
                continue
            col = C.live_color(j)
            try:
                coarse, fine = path_points(e["response"])
                self._draw_path(f"live/{j}/coarse_path", coarse, col, 3.0)
                self._draw_path(f"live/{j}/fine_path", fine, col, 2.0)
                goal = pose_of(e["response"].get("goal"), "/goal")
            except LampError:
                log.warning("live query %s has no drawable goal", e["query_id"])
                continue
            self._draw_frustum(f"live/{j}/goal", goal, col, scale)
            text = ((e["request"] or {}).get("goal") or {}).get("text") or "(embedding)"
            self._add(f"live/{j}/label", self.scene.add_label, f"live: {text}",
                      position=self.to_scene(goal[:3]) + np.array([0.0, 0.0, 0.4 * scale]),
                      font_screen_scale=0.7, anchor="bottom-center")

    def _update_live_text(self) -> None:
        if "live_info" not in self.gui:
            return
        if not self.live:
            self.gui["live_info"].content = "*Live mode is off.*"
            return
        if not self.live_queries:
            self.gui["live_info"].content = "*Waiting for queries to POST /v1/query…*"
            return
        rows = []
        for j, e in enumerate(self.live_queries):
            text = ((e["request"] or {}).get("goal") or {}).get("text") or "(embedding)"
            score = (e["response"].get("goal") or {}).get("score")
            here = "" if (e["site_id"], e["level"]) == (self.site_id, self.level) else " (other level)"
            rgb = "#%02x%02x%02x" % C.live_color(j)
            sc = f"{score:.3f}" if isinstance(score, (int, float)) else "?"
            rows.append(f"- <span style='color:{rgb}'>■</span> {time.strftime('%H:%M:%S', time.localtime(e['received']))} "
                        f"`{text}` → {sc} on {e['site_id']}/{e['level']}{here}")
        self.gui["live_info"].content = "\n".join(rows)


def start_viewer(backend: Any, host: str = "127.0.0.1", port: int = 8080, *,
                 config: ViewerConfig | None = None, verbose: bool = False) -> LampViewer:
    """Start the viewer on ``host:port`` (port 0: any free port; a busy port moves to the
    next free one — read ``LampViewer.url``) and show the first site's first level."""
    check_backend(backend)
    server = viser.ViserServer(host=host, port=int(port), label="LAMP viewer", verbose=verbose)
    try:
        return LampViewer(backend, server, config or ViewerConfig(), host)
    except BaseException:
        server.stop()
        raise
