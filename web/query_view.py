"""The query view of one browser: the start it queries from, its last answer and the
candidate picked (state), the Query folder (``panels.QueryPanel``) and the query layer
(``layers.QueryLayer``: start, goal, routes, candidate markers).

The session runs a search (``ClientSession.run_query``: the answer also recolours the nodes
and asks for a heatmap); this view builds the request, keeps and draws the answer.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from lamp_core.geometry import base_quat_from_yaw, camera_quat_from_yaw, yaw_from_camera_quat

from .backend import optional_method
from .convert import camera_pose_of, path_points, pose_to_json
from .errors import ViewerError
from .panels import NONE, QueryPanel, set_options
from .scene import ray_plane_z

if TYPE_CHECKING:  # pragma: no cover
    from .host import SessionHost


def _num(v: Any, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, (int, float)) else "?"


class QueryView:
    """Start, request and answer of one browser (implements ``actions.QueryActions``)."""

    def __init__(self, host: SessionHost, gui: Any) -> None:
        self.host = host
        cfg = host.config
        self.panel = QueryPanel(gui, self, cfg.top_k, cfg.start_yaw_deg)
        self.layer = host.layers.query
        self.start_pose: np.ndarray | None = None  # [7] world, xyzw (camera)
        self.last_request: dict | None = None
        self.last_response: dict | None = None
        self.last_text: str | None = None
        self.selected_candidate: int | None = None

    def reset(self) -> None:
        """Another level is shown: no answer, no candidate."""
        self.last_request = self.last_response = self.last_text = None
        self.selected_candidate = None

    def clear_panel(self) -> None:
        self.host.sync(lambda: set_options(self.panel.candidate, [], None))
        self.panel.candidate_info.content = ""
        self.panel.result.content = "*No query yet.*"

    def show_heading(self, yaw: float) -> None:
        """Set the heading slider to ``yaw`` (rad, rounded to 5°) without moving the start."""
        self.host.sync(lambda: setattr(self.panel.start_yaw, "value", round(math.degrees(yaw) / 5.0) * 5.0))

    # ------------------------------------------------------------------ start
    def set_start_pose(self, pose: np.ndarray) -> None:
        """Start pose ``[7]`` (world, camera, xyzw) of this browser's next query."""
        p = np.asarray(pose, dtype=np.float64).reshape(7)
        if not np.all(np.isfinite(p)) or np.linalg.norm(p[3:]) < 1e-9:
            raise ViewerError(f"start pose must be 7 finite numbers with a non-zero quaternion, got {p}",
                              code="BAD_POSE")
        p[3:] /= np.linalg.norm(p[3:])
        with self.host.lock:
            self.start_pose = p
            self.layer.draw_start(self.host.frame, p)
            yaw = math.degrees(float(yaw_from_camera_quat(p[3:])))
            self.panel.start_info.content = (f"Start (blue): x {p[0]:.2f}, y {p[1]:.2f}, z {p[2]:.2f}, "
                                             f"heading {yaw:.0f}°. Click the floor to move it.")

    def set_start(self, position: np.ndarray, yaw: float | None = None) -> None:
        """Start at world ``position [3]`` looking along ``yaw`` (rad; default: the heading slider)."""
        if yaw is None:
            yaw = math.radians(float(self.panel.start_yaw.value))
        q = camera_quat_from_yaw(float(yaw))  # [4] xyzw, horizontal optical axis
        self.set_start_pose(np.concatenate([np.asarray(position, dtype=np.float64).reshape(3), q]))

    def set_start_from_ray(self, ray_origin: np.ndarray, ray_direction: np.ndarray) -> np.ndarray | None:
        """Intersect a click ray (scene coordinates) with the start plane and start there."""
        frame = self.host.frame
        hit = ray_plane_z(ray_origin, ray_direction, self.host.start_plane_z - frame.origin[2])
        if hit is None:
            return None
        p_world = frame.to_world(hit)
        self.set_start(p_world)
        return p_world

    def on_scene_click(self, event: Any) -> None:
        if self.host.lamp_map is None:
            return
        hit = self.host.guarded(event, self.set_start_from_ray, np.asarray(event.ray_origin),
                                np.asarray(event.ray_direction))
        if hit is None:
            self.host.status.set("That click does not hit the floor plane; click on the map.")

    # ------------------------------------------------------------------ request and answer
    def build_request(self, text: str, *, top_k: int | None = None) -> dict:
        """The ``POST /v1/query`` body the search button sends: the start as a REP 103 base_link
        pose with the start camera's heading; ``return_node_scores`` for the node colours."""
        if not isinstance(text, str) or not text.strip():
            raise ViewerError("type a goal (e.g. 'the red fire extinguisher') before searching", code="BAD_GOAL")
        if self.host.site_id is None or self.start_pose is None:
            raise ViewerError("no map selected", code="UNKNOWN_SITE")
        k = int(top_k if top_k is not None else self.panel.top_k.value)
        yaw = float(yaw_from_camera_quat(self.start_pose[3:]))
        pose = np.concatenate([self.start_pose[:3], base_quat_from_yaw(yaw)])  # [7] base_link
        return {"site_id": self.host.site_id, "goal": {"text": text.strip()},
                "start": {"level_name": self.host.level, "pose": pose_to_json(pose)},
                "options": {"top_k": k, "return_node_scores": True, "detail": "full"}}  # candidates, full polylines

    def node_similarities(self, request: dict, response: dict) -> np.ndarray | None:
        """``[K]`` cosine of each sampled node: the answer's node scores, else the backend's."""
        host = self.host
        k = len(host.lamp_map.graph.poses)
        sims = response.get("node_scores")
        if sims is None:
            sims = (response.get("scores") or {}).get("node_similarities")
        if sims is None:
            fn = optional_method(host.backend, "node_similarities")
            if fn is not None:
                sims = fn(host.site_id, host.level, request["goal"]["text"])
        if sims is None:
            return None
        sims = np.asarray(sims, dtype=np.float64).reshape(-1)
        if len(sims) != k:
            raise ViewerError(f"got {len(sims)} node similarities for {k} sampled nodes")
        return sims

    def answered(self, request: dict, response: dict) -> None:
        """Keep ``response`` to ``request`` as this browser's last answer."""
        self.last_request, self.last_response, self.last_text = request, response, request["goal"]["text"]
        self.selected_candidate = None

    def draw_answer(self, response: dict) -> None:
        self.layer.draw_answer(self.host.frame, response, self.last_text, self.on_candidate_click,
                               self.host.config.label_candidates)

    def result_points(self, response: dict | None = None) -> np.ndarray:
        """World ``[N, 3]``: start, both routes and the goal of ``response`` (default: the last)."""
        response = response or self.last_response
        pts = [] if self.start_pose is None else [self.start_pose[None, :3]]
        if response is not None:
            coarse, fine = path_points(response)
            pts += [coarse, fine, camera_pose_of(response.get("goal") or {}, "/goal")[None, :3]]
        return np.concatenate(pts, 0) if pts else np.zeros((0, 3))

    def on_candidate_click(self, index: int) -> None:
        self.host.guarded(None, self.show_candidate, index)

    def show_candidate(self, index: int | None) -> None:
        """Details of candidate ``index`` (0-based rank) in the panel; its marker turns amber."""
        with self.host.lock:
            cands = (self.last_response or {}).get("candidates") or []
            if index is None or not 0 <= index < len(cands):
                self.selected_candidate = None
                self.layer.highlight_candidate(None)
                self.panel.candidate_info.content = ""
                return
            c = cands[index]
            p = camera_pose_of(c, f"/candidates/{index}")
            self.selected_candidate = index
            self.layer.highlight_candidate(index)
            self.panel.candidate_info.content = (
                f"**Candidate #{index + 1}** (amber): score {_num(c.get('score'), '.3f')}, κ "
                f"{_num(c.get('kappa'), '.1f')}, yaw {_num(c.get('yaw'), '.2f')} rad, node {c.get('node_id', '?')}, "
                f"at x {p[0]:.2f}, y {p[1]:.2f}")
            labels = list(self.panel.candidate.options)
            if index < len(labels) - 0 and labels[0] != NONE:
                self.host.sync(lambda: setattr(self.panel.candidate, "value", labels[index]))

    def update_result(self, response: dict) -> None:
        goal = response.get("goal") or {}
        coarse = response.get("coarse_path") or {}
        fine = response.get("fine_path") or {}
        timing = response.get("timing_ms") or {}
        cands = response.get("candidates") or []
        t = ", ".join(f"{k} {_num(v, '.1f')}" for k, v in timing.items() if isinstance(v, (int, float)))
        lines = [f"**Goal** (crimson) score {_num(goal.get('score'), '.3f')}, **κ {_num(goal.get('kappa'), '.1f')}**, "
                 f"yaw {_num(goal.get('yaw'), '.2f')} rad, level {goal.get('level_name', self.host.level)}",
                 f"Coarse path (orange) {_num(coarse.get('length_m'), '.1f')} m, fine path (magenta) "
                 f"{_num(fine.get('length_m'), '.1f')} m",
                 f"{len(cands)} candidates (small grey markers numbered by rank; click one for details)"]
        if t:
            lines.append(f"Timing (ms): {t}")
        self.panel.result.content = "  \n".join(lines)
        opts = [f"#{i + 1} score {_num(c.get('score'), '.3f')}" for i, c in enumerate(cands)]
        self.host.sync(lambda: set_options(self.panel.candidate, opts, None))
        self.panel.candidate_info.content = ""

    # ------------------------------------------------------------------ actions.QueryActions
    def on_search(self, event: Any) -> None:
        host = self.host
        btn = self.panel.search
        btn.disabled = True
        try:
            host.status.set("Searching…")
            t0 = time.perf_counter()
            out = host.guarded(event, host.run_query, self.panel.text.value, heatmap=False)
            if out is None:
                return
            t_query = 1e3 * (time.perf_counter() - t0)
            if host.config.heatmap_on_query and optional_method(host.backend, "heatmap") is not None:
                host.status.set(f"Answered in {t_query:.0f} ms; computing the heatmap…")
                t1 = time.perf_counter()
                if host.guarded(event, host.update_heatmap) is None and host.layers.heatmap.image is None:
                    return
                host.status.set(f"Answered in {t_query:.0f} ms (query + drawing); heatmap in "
                                f"{1e3 * (time.perf_counter() - t1):.0f} ms.")
            else:
                host.status.set(f"Answered in {t_query:.0f} ms (query + drawing).")
        finally:
            btn.disabled = False

    def on_start_heading(self, event: Any, degrees: float) -> None:
        if not self.host.syncing and self.start_pose is not None:
            self.host.guarded(event, self.set_start, self.start_pose[:3], math.radians(degrees))

    def on_candidate_chosen(self, event: Any, index: int | None) -> None:
        if not self.host.syncing:
            self.host.guarded(event, self.show_candidate, index)
