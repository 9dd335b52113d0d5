"""The query engine: one implementation of ``POST /v1/query`` shared by the HTTP route and
the viewer (:mod:`app.viewer_backend`).

It validates the start pose and goal, embeds text goals with the map's own encoder
(cached), runs the map's two-stage search on the registry entry it looked up (a
replacement installed meanwhile does not affect it), and shapes the result as ROS-style
JSON. Every answered query can be published to live subscribers.
"""

from __future__ import annotations

import base64
import binascii
import io
import logging
import math
import queue
import contextlib
import threading
import time
import uuid
from collections import OrderedDict
from typing import Any, Callable

import numpy as np

from lamp_core.errors import ConfigError, LampError

from .errors import ApiError
from .registry import LoadedMap, MapRegistry
from .schemas import (CandidateOut, CoarsePath, FinePath, Goal, GoalOut, PathNode, Point, Pose, PoseOnLevel,
                      Quaternion, QueryRequest, QueryResponse, Start, Timing)
from .settings import Settings

log = logging.getLogger("lamp.engine")

Subscriber = Callable[[dict, dict], None]
_THREAD = threading.local()


# ---------------------------------------------------------------------- pose helpers
def pose_json(p: np.ndarray) -> Pose:
    """``[7]`` (tx, ty, tz, qx, qy, qz, qw) -> ROS ``Pose``."""
    p = [float(v) for v in p]
    return Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(x=p[3], y=p[4], z=p[5], w=p[6]))


def camera_yaw(q: np.ndarray) -> float:
    from lamp_core.geometry import yaw_from_camera_quat

    return float(yaw_from_camera_quat(np.asarray(q, dtype=np.float64)))


def base_pose_json(position: np.ndarray, yaw: float) -> Pose:
    from lamp_core.geometry import base_quat_from_yaw

    q = base_quat_from_yaw(float(yaw))
    return pose_json(np.concatenate([np.asarray(position, dtype=np.float64)[:3], q]))


def start_pose_array(start: Start) -> np.ndarray:
    """Validate the start and return it as a camera pose ``[7]`` (OpenCV axes, the map's convention).

    A ``base_link`` orientation (or a bare ``yaw``) becomes a level camera with that heading.
    """
    from lamp_core.geometry import camera_quat_from_yaw, canonicalize_quat, yaw_from_base_quat

    if start.frame_id != "map":
        raise ApiError("BAD_POSE", f"start.frame_id is {start.frame_id!r}; send the pose in the 'map' frame "
                                   f"(REP 105: odom drifts)", errors=[{"pointer": "/start/frame_id",
                                                                       "detail": "must be 'map'"}])
    if start.pose is not None and start.pose.orientation is not None:
        pos = start.pose.position
        o = start.pose.orientation
        t = np.array([pos.x, pos.y, pos.z], dtype=np.float64)
        q = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise ApiError("BAD_POSE", "start position has non-finite values",
                           errors=[{"pointer": "/start/pose/position", "detail": "non-finite"}])
        if not np.all(np.isfinite(q)):
            raise ApiError("BAD_POSE", "start orientation has non-finite values",
                           errors=[{"pointer": "/start/pose/orientation", "detail": "non-finite"}])
        n = float(np.linalg.norm(q))
        if n < 1e-9:
            raise ApiError("BAD_POSE", "start orientation is the zero quaternion",
                           errors=[{"pointer": "/start/pose/orientation", "detail": "zero quaternion"}])
        if abs(n - 1.0) > 0.05:
            raise ApiError("BAD_POSE", f"start orientation is not a unit quaternion (norm {n:.4g})",
                           errors=[{"pointer": "/start/pose/orientation", "detail": f"norm {n:.4g}, expected 1"}])
        q = canonicalize_quat(q / n)
        if start.orientation_frame == "base_link":
            q = camera_quat_from_yaw(float(yaw_from_base_quat(q)))
    else:
        where = "/start/pose" if start.pose is not None else "/start"
        pos = start.pose.position if start.pose is not None else start.position
        yaw = float(start.pose.yaw if start.pose is not None else start.yaw)
        t = np.array([pos.x, pos.y, pos.z], dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise ApiError("BAD_POSE", "start position has non-finite values",
                           errors=[{"pointer": f"{where}/position", "detail": "non-finite"}])
        if not math.isfinite(yaw):
            raise ApiError("BAD_POSE", "start yaw is not finite",
                           errors=[{"pointer": f"{where}/yaw", "detail": "non-finite"}])
        q = camera_quat_from_yaw(yaw)
    return np.concatenate([t, np.asarray(q, dtype=np.float64)])


def path_headings(points: np.ndarray, final_yaw: float | None = None) -> np.ndarray:
    """Heading (rad) of travel at each of ``points`` ``[P, 3]``: towards the next distinct point."""
    P = len(points)
    yaws = np.zeros(P)
    last = final_yaw if final_yaw is not None else 0.0
    for i in range(P - 1, -1, -1):
        j = i + 1
        while j < P and np.linalg.norm(points[j, :2] - points[i, :2]) < 1e-6:
            j += 1
        if j < P:
            d = points[j, :2] - points[i, :2]
            last = float(np.arctan2(d[1], d[0]))
        yaws[i] = last
    return yaws


# ---------------------------------------------------------------------- live feed
class LiveFeed:
    """Delivers (request, response) pairs to subscribers on one worker thread (bounded queue:
    a slow subscriber drops events, never slows queries)."""

    def __init__(self, maxsize: int = 256) -> None:
        self._subs: list[Subscriber] = []
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._thread: threading.Thread | None = None
        self.dropped = 0

    def subscribe(self, callback: Subscriber) -> Callable[[], None]:
        with self._lock:
            self._subs.append(callback)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="lamp-live-feed", daemon=True)
                self._thread.start()

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subs:
                    self._subs.remove(callback)

        return unsubscribe

    def publish(self, request: dict, response: dict) -> None:
        with self._lock:
            if not self._subs:
                return
        try:
            self._queue.put_nowait((request, response))
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            with self._lock:
                subs = list(self._subs)
            for cb in subs:
                try:
                    cb(*item)
                except Exception:  # noqa: BLE001 - a subscriber must not kill the feed
                    log.exception("live-query subscriber failed")
            self._queue.task_done()

    def flush(self, timeout: float = 5.0) -> None:
        """Wait until queued events are delivered (tests)."""
        deadline = time.monotonic() + timeout
        while self._queue.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.005)

    def stop(self) -> None:
        if self._thread is not None:
            try:
                self._queue.put_nowait(None)
            except queue.Full:
                pass


# ---------------------------------------------------------------------- engine
class QueryEngine:
    """Answers :class:`QueryRequest` objects on the maps of a :class:`MapRegistry`."""

    def __init__(self, settings: Settings, registry: MapRegistry, metrics=None, feed: LiveFeed | None = None,
                 is_ready: Callable[[], bool] | None = None, text_cache_size: int = 4096) -> None:
        self.settings = settings
        self.registry = registry
        self.metrics = metrics
        self.feed = feed or LiveFeed()
        self.is_ready = is_ready or (lambda: True)
        self._text_cache: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()
        self._text_cache_size = text_cache_size
        self._heatmap_cache: OrderedDict[tuple, Any] = OrderedDict()
        """Recent heatmaps (keyed by map version, so a replaced map is never served stale)."""
        self._cache_lock = threading.Lock()
        self._heatmap_slots = threading.BoundedSemaphore(settings.heatmap_concurrency)
        """At most ``LAMP_HEATMAP_CONCURRENCY`` heatmaps are computed at once; more get 503."""

    # ------------------------------------------------------------------ lookup
    def resolve(self, site_id: str, level_name: str | None) -> LoadedMap:
        """The registry entry for a query's site and start level (``level_name`` optional on
        one-level sites)."""
        if not self.registry.has_site(site_id) and not self.is_ready():
            raise ApiError("NOT_READY", "maps are still loading; retry shortly", headers={"Retry-After": "5"})
        if level_name is None:
            names = self.registry.level_names(site_id)
            if len(names) > 1:
                raise ApiError("UNKNOWN_LEVEL", f"site {site_id!r} has several levels "
                                                f"({', '.join(names)}): give start.level_name",
                               errors=[{"pointer": "/start/level_name", "detail": "required on this site"}])
            level_name = names[0] if names else ""
        return self.registry.get(site_id, level_name)

    # ------------------------------------------------------------------ goals
    def embed_text(self, encoder_id: str, text: str) -> np.ndarray:
        """Unit embedding ``[d]`` of ``text`` by the encoder ``encoder_id`` (LRU-cached)."""
        key = (encoder_id, text)
        with self._cache_lock:
            hit = self._text_cache.get(key)
            if hit is not None:
                self._text_cache.move_to_end(key)
                return hit
        from lamp_core.encoders import get_encoder

        enc = get_encoder(encoder_id, device=self.settings.device)
        z = np.asarray(enc.embed_text([text]), dtype=np.float32)[0]  # [d]
        with self._cache_lock:
            self._text_cache[key] = z
            while len(self._text_cache) > self._text_cache_size:
                self._text_cache.popitem(last=False)
        return z

    def check_text(self, text: str, pointer: str = "/goal/text") -> str:
        if not text.strip():
            raise ApiError("EMPTY_TEXT", "the goal text is empty", errors=[{"pointer": pointer, "detail": "empty"}])
        if len(text) > self.settings.max_text_length:
            raise ApiError("TEXT_TOO_LONG", f"the goal text has {len(text)} characters; the limit is "
                                            f"{self.settings.max_text_length} (LAMP_MAX_TEXT_LENGTH)",
                           errors=[{"pointer": pointer, "detail": "too long"}])
        return text.strip()

    def goal_vector(self, goal: Goal, lamp_map) -> np.ndarray:
        """The goal's unit embedding ``[d]`` in the map's embedding space."""
        given = [k for k in ("text", "embedding", "image") if getattr(goal, k) is not None]
        if len(given) != 1:
            raise ApiError("BAD_GOAL", f"the goal needs exactly one of text, embedding or image; got "
                                       f"{', '.join(given) or 'none'}",
                           errors=[{"pointer": "/goal", "detail": "exactly one of text, embedding, image"}])
        if goal.text is not None:
            return self.embed_text(lamp_map.encoder_id, self.check_text(goal.text))
        if goal.embedding is not None:
            return lamp_map.planner.check_goal(goal.embedding)  # QueryError: WRONG_DIMENSION / BAD_GOAL
        return self._embed_image(goal.image, lamp_map)

    def _embed_image(self, data: str, lamp_map) -> np.ndarray:
        from lamp_core.encoders import get_encoder

        enc = get_encoder(lamp_map.encoder_id, device=self.settings.device)
        if not callable(getattr(enc, "embed_images", None)):
            raise ApiError("GOAL_NOT_SUPPORTED", f"this map's encoder ({lamp_map.encoder_id}) embeds text only; "
                                                 f"send goal.text or goal.embedding",
                           errors=[{"pointer": "/goal/image", "detail": "not supported by this map"}])
        if data.startswith("data:") and "," in data:
            data = data.split(",", 1)[1]
        try:
            raw = base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise ApiError("BAD_GOAL", "goal.image is not valid base64",
                           errors=[{"pointer": "/goal/image", "detail": "invalid base64"}]) from None
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(io.BytesIO(raw)) as im:
                if im.width * im.height > 40_000_000:
                    raise ApiError("BAD_GOAL", f"goal.image is {im.width}x{im.height}: too many pixels",
                                   errors=[{"pointer": "/goal/image", "detail": "too many pixels"}])
                img = im.convert("RGB")
        except ApiError:
            raise
        except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as e:
            raise ApiError("BAD_GOAL", f"goal.image is not a readable image: {e}",
                           errors=[{"pointer": "/goal/image", "detail": "unreadable image"}]) from None
        z = np.asarray(enc.embed_images([img]), dtype=np.float32)[0]
        return z / max(float(np.linalg.norm(z)), 1e-12)

    # ------------------------------------------------------------------ heatmap limits
    @contextlib.contextmanager
    def heatmap_slot(self, lamp_map):
        """Hold one of the ``LAMP_HEATMAP_CONCURRENCY`` heatmap slots (503 ``HEATMAP_BUSY`` with
        ``Retry-After`` when none is free: a burst of heatmaps must not starve queries), with
        the map's grid cache sized by ``LAMP_HEATMAP_CACHE_BYTES``."""
        from lamp_core.grid import GridConfig

        if not self._heatmap_slots.acquire(blocking=False):
            if self.metrics is not None:
                self.metrics.outcome("HEATMAP_BUSY")
            raise ApiError("HEATMAP_BUSY", f"{self.settings.heatmap_concurrency} heatmap(s) are being computed; "
                                           f"retry shortly (LAMP_HEATMAP_CONCURRENCY)", headers={"Retry-After": "1"})
        try:
            want = GridConfig(max_bytes=self.settings.heatmap_max_bytes, cache_bytes=self.settings.heatmap_cache_bytes)
            if lamp_map.grid_config != want:
                lamp_map.configure_grids(want)
            yield
        finally:
            self._heatmap_slots.release()

    # ------------------------------------------------------------------ query
    def _thread_setup(self) -> None:
        """Apply ``LAMP_TORCH_THREADS`` to the calling worker thread (torch keeps the setting per
        thread once a thread has used it)."""
        n = self.settings.resolved_torch_threads
        if n > 0 and not getattr(_THREAD, "torch_threads_set", False):
            import torch

            if torch.get_num_threads() != n:
                torch.set_num_threads(n)
            _THREAD.torch_threads_set = True

    def query(self, req: QueryRequest, *, publish: bool = False) -> QueryResponse:
        """Answer one query; records metrics; publishes to live subscribers when ``publish``."""
        self._thread_setup()
        try:
            resp = self._query(req)
        except (ApiError, LampError) as e:
            if self.metrics is not None:
                self.metrics.outcome(getattr(e, "code", "LAMP_ERROR"))
            log.info("query on %s refused: %s", req.site_id, getattr(e, "code", "LAMP_ERROR"))
            raise
        except Exception:
            if self.metrics is not None:
                self.metrics.outcome("INTERNAL")
            raise
        if self.metrics is not None:
            self.metrics.outcome(None)
            self.metrics.observe_stages(resp.timing_ms.model_dump())
        log.info("query %s on %s/%s v%d: goal node %d, score %.3f, %.1f ms", resp.query_id, resp.site_id,
                 resp.level_name, resp.map_version, resp.goal.node_id, resp.goal.score, resp.timing_ms.total)
        if publish:
            self.feed.publish(req.model_dump(mode="json"), resp.model_dump(mode="json"))
        return resp

    def _query(self, req: QueryRequest) -> QueryResponse:
        t0 = time.perf_counter()
        opts = req.options
        if opts.top_k > self.settings.max_top_k:
            raise ApiError("BAD_OPTIONS", f"options.top_k = {opts.top_k} exceeds the limit "
                                          f"{self.settings.max_top_k} (LAMP_MAX_TOP_K)",
                           errors=[{"pointer": "/options/top_k", "detail": f"at most {self.settings.max_top_k}"}])
        entry = self.resolve(req.site_id, req.start.level_name)
        lamp_map = entry.map
        start = start_pose_array(req.start)  # [7], camera convention
        t_embed0 = time.perf_counter()
        z = self.goal_vector(req.goal, lamp_map)  # [d]
        t_embed = (time.perf_counter() - t_embed0) * 1e3
        try:
            res = lamp_map.query(z, start, top_k=opts.top_k, **opts.planner_kwargs())
        except ConfigError as e:
            field = getattr(e, "pointer", None) or ""
            raise ApiError("BAD_OPTIONS", str(e),
                           errors=[{"pointer": f"/options/{field}" if field else "/options", "detail": str(e)}]) from None
        total = (time.perf_counter() - t0) * 1e3
        return self._shape(req, entry, res, start, z, timing={
            "text_embed": t_embed if req.goal.text is not None else 0.0,
            "coarse": float(res.timing_ms.get("coarse", 0.0)),
            "fine": float(res.timing_ms.get("fine", 0.0)),
            "total": total,
        })

    def _shape(self, req: QueryRequest, entry: LoadedMap, res, start: np.ndarray, z: np.ndarray,
               timing: dict[str, float]) -> QueryResponse:
        lamp_map = entry.map
        lv = entry.level_name
        poses = np.asarray(lamp_map.graph.poses, dtype=np.float64)  # [K, 7]
        kappa_nodes = lamp_map.node_embeddings()[1]  # [K]
        node_scores = np.asarray(res.node_scores, dtype=np.float64)  # [K]

        def node_out(i: int) -> PathNode:
            return PathNode(node_id=int(i), level_name=lv, pose=pose_json(poses[i]), yaw=camera_yaw(poses[i, 3:]))

        goal_pose = np.asarray(res.goal_pose, dtype=np.float64)
        goal_yaw = float(res.goal_yaw)
        mean_cos = getattr(res, "goal_mean_cosine", None)
        goal = GoalOut(level_name=lv, pose=pose_json(goal_pose), base_pose=base_pose_json(goal_pose[:3], goal_yaw),
                       yaw=goal_yaw, score=float(res.goal_score), kappa=float(res.goal_kappa),
                       mean_cosine=float(mean_cos) if mean_cos is not None and math.isfinite(mean_cos) else None,
                       node_id=int(res.goal_node))
        candidates = [CandidateOut(node_id=int(c.node), level_name=lv, pose=pose_json(c.pose),
                                   yaw=camera_yaw(np.asarray(c.pose)[3:]), score=float(c.score),
                                   kappa=float(c.kappa)) for c in res.candidates]
        wp = np.asarray(res.coarse_waypoints, dtype=np.float64).reshape(-1, 3)  # [P, 3]
        heads = path_headings(wp, final_yaw=camera_yaw(poses[res.goal_node, 3:]) if len(poses) else 0.0)
        waypoints = [PoseOnLevel(level_name=lv, pose=base_pose_json(p, h), yaw=float(h)) for p, h in zip(wp, heads)]
        coarse = CoarsePath(level_name=lv, nodes=[node_out(i) for i in res.coarse_nodes], waypoints=waypoints,
                            length_m=float(res.coarse_length_m))
        fine_poses = np.asarray(res.fine_poses, dtype=np.float64).reshape(-1, 7)
        fine = FinePath(level_name=lv, poses=[PoseOnLevel(level_name=lv, pose=pose_json(p), yaw=camera_yaw(p[3:]))
                                              for p in fine_poses], length_m=float(res.fine_length_m))
        sorted_scores = np.sort(node_scores)[::-1]
        best_node = float(node_scores[res.goal_node])
        scores = {
            "goal": float(res.goal_score),
            "best_node": best_node,
            "fine_gain": float(res.goal_score) - best_node,
            "margin": float(sorted_scores[0] - sorted_scores[1]) if len(sorted_scores) > 1 else 0.0,
            "node_mean": float(node_scores.mean()) if len(node_scores) else 0.0,
            "goal_node_kappa": float(kappa_nodes[res.goal_node]),
            "start_node_distance_m": float(np.linalg.norm(poses[res.start_node, :3] - start[:3])),
            "path_length_m": float(res.coarse_length_m) + float(res.fine_length_m),
        }
        scores = {k: (v if math.isfinite(v) else 0.0) for k, v in scores.items()}
        return QueryResponse(
            query_id=uuid.uuid4().hex, site_id=entry.site_id, level_name=lv, goal=goal, candidates=candidates,
            coarse_path=coarse, fine_path=fine, scores=scores, timing_ms=Timing(**timing),
            map_version=entry.version, encoder=lamp_map.encoder_id, simulated=bool(lamp_map.simulated),
            node_scores=[float(v) for v in node_scores] if req.options.return_node_scores else None,
        )

    # ------------------------------------------------------------------ heatmap
    def heatmap(self, site_id: str, level_name: str, text: str, *, height: float | None, resolution: float,
                max_cells: int | None = None):
        """``(entry, Heatmap)`` of the cosine to ``text`` over a grid of the level."""
        self._thread_setup()
        if not self.registry.has_site(site_id) and not self.is_ready():
            raise ApiError("NOT_READY", "maps are still loading; retry shortly", headers={"Retry-After": "5"})
        entry = self.registry.get(site_id, level_name)
        cells = min(max_cells or self.settings.max_heatmap_cells, self.settings.max_heatmap_cells)
        text = self.check_text(text, pointer="/query/text")
        key = (entry.site_id, entry.level_name, entry.version, text, height, float(resolution), cells)
        with self._cache_lock:
            hit = self._heatmap_cache.get(key)
            if hit is not None:
                self._heatmap_cache.move_to_end(key)
                return entry, hit
        z = self.embed_text(entry.map.encoder_id, text)
        with self.heatmap_slot(entry.map):
            hm = entry.map.similarity_grid(z, height=height, resolution=resolution, max_cells=cells,
                                           max_bytes=self.settings.heatmap_max_bytes)
        if self.metrics is not None:
            self.metrics.heatmaps_total.inc()
        with self._cache_lock:
            self._heatmap_cache[key] = hm
            while len(self._heatmap_cache) > 16:
                self._heatmap_cache.popitem(last=False)
        return entry, hm

