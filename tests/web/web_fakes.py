"""A fake map and a fake backend for the viewer tests (no torch, no service).

Imported by the tests as ``web_fakes`` (a unique module name: every tests/ folder has
its own ``conftest``).

``FakeMap`` has what the viewer reads from a ``LampMap`` (``site, level, elevation,
encoder_id, simulated, graph (poses [K, 7], edges [E, 2], polylines), traversal,
bounds()``). ``FakeBackend`` answers queries in the service's JSON shape
(``app.schemas.QueryResponse``): the goal is the node of highest cosine between a
random per-node embedding and a text embedding derived from the text, and paths follow
the graph. It publishes every answer to its subscribers, as the service does.
"""

from __future__ import annotations

import threading
import uuid
import zlib
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from lamp_core.geometry import base_quat_from_yaw, camera_quat_from_yaw, yaw_from_camera_quat
from web.convert import pose_from_json

DIM = 16
FAR = np.array([5000.0, -3000.0, 0.0])
"""World offset of the test sites: far from the origin, so recentring is exercised."""


@dataclass
class FakeGraph:
    poses: np.ndarray  # [K, 7]
    edges: np.ndarray  # [E, 2]
    polylines: list  # E x [k, 3]

    @property
    def num_nodes(self) -> int:
        return len(self.poses)

    @property
    def num_edges(self) -> int:
        return len(self.edges)


@dataclass
class FakeMap:
    site: str
    level: str
    graph: FakeGraph
    elevation: float = 0.0
    traversal: np.ndarray | None = None  # [T, 3]
    encoder_id: str = "fake:test"
    simulated: bool = True
    mu: np.ndarray = field(default=None)  # [K, d] unit rows
    floorplan: object = None  # lamp_core.floorplan.FloorPlan or None

    def bounds(self):
        pts = self.graph.poses[:, :3]
        if self.traversal is not None:
            pts = np.concatenate([pts, self.traversal], 0)
        return pts.min(0), pts.max(0)


@dataclass
class FakeHeatmap:
    xs: np.ndarray
    ys: np.ndarray
    sims: np.ndarray
    height: float
    resolution: float


def text_embedding(text: str, dim: int = DIM) -> np.ndarray:
    rng = np.random.default_rng(zlib.crc32(text.encode()))
    z = rng.normal(size=dim)
    return z / np.linalg.norm(z)


def loop_map(site="campus", level="L1", n=60, radius=20.0, elevation=0.0, cam_h=1.2, seed=0,
             offset=FAR) -> FakeMap:
    """Nodes on a circle (heading tangent), edges between neighbours with 3-point polylines
    that bulge outwards (so polyline segments differ from straight edges)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, elevation + cam_h)], 1) + offset
    yaw = a + np.pi / 2
    poses = np.concatenate([pos, camera_quat_from_yaw(yaw)], 1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], 1)
    polylines = []
    for u, v in edges:
        mid = (pos[u] + pos[v]) / 2
        out = mid - offset
        out[2] = 0
        mid = mid + 0.3 * out / np.linalg.norm(out)
        polylines.append(np.stack([pos[u], mid, pos[v]]))
    at = np.linspace(0, 2 * np.pi, 5 * n, endpoint=False)
    trav = np.stack([radius * np.cos(at), radius * np.sin(at), np.full(5 * n, elevation + cam_h)], 1) + offset
    rng = np.random.default_rng(seed)
    mu = rng.normal(size=(n, DIM))
    mu /= np.linalg.norm(mu, axis=1, keepdims=True)
    return FakeMap(site, level, FakeGraph(poses, edges, polylines), elevation, trav, mu=mu)


class FakeBackend:
    """Implements ``ViewerBackend`` (+ the optional methods unless disabled)."""

    def __init__(self, maps: list[FakeMap], *, node_scores_in_response: bool = True,
                 goal_offset=(0.5, 0.3, 0.0)):
        self.goal_offset = np.asarray(goal_offset, dtype=np.float64)
        """Refined goal minus the goal node's position (m): the fine path's extent."""
        self.maps = {(m.site, m.level): m for m in maps}
        self.requests: list[dict] = []
        self.heatmap_calls: list[tuple] = []
        self._subs: list = []
        self._lock = threading.Lock()
        self.node_scores_in_response = node_scores_in_response

    # -- required
    def list_sites(self) -> list[dict]:
        sites: dict[str, list] = {}
        for (s, lv), m in self.maps.items():
            sites.setdefault(s, []).append({"level_name": lv, "elevation_m": m.elevation})
        return [{"site_id": s, "levels": lvs} for s, lvs in sites.items()]

    def get_map(self, site_id, level_name):
        return self.maps[(site_id, level_name)]

    def subscribe(self, callback):
        with self._lock:
            self._subs.append(callback)

        def unsubscribe():
            with self._lock:
                if callback in self._subs:
                    self._subs.remove(callback)
        return unsubscribe

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)

    def publish(self, request, response):
        with self._lock:
            subs = list(self._subs)
        for cb in subs:
            cb(request, response)

    def query(self, request: dict) -> dict:
        self.requests.append(request)
        response = self.answer(request)
        self.publish(request, response)
        return response

    # -- optional
    def node_similarities(self, site_id, level_name, text):
        m = self.maps[(site_id, level_name)]
        return m.mu @ text_embedding(text)

    def heatmap(self, site_id, level_name, text, height, resolution):
        self.heatmap_calls.append((site_id, level_name, text, height, resolution))
        m = self.maps[(site_id, level_name)]
        lo, hi = m.bounds()
        nx_, ny_ = (np.ceil((hi[:2] - lo[:2]) / resolution).astype(int))
        xs = lo[0] + (np.arange(nx_) + 0.5) * resolution
        ys = lo[1] + (np.arange(ny_) + 0.5) * resolution
        X, Y = np.meshgrid(xs, ys)  # [H, W]
        node_sims = self.node_similarities(site_id, level_name, text)
        _, nearest = cKDTree(m.graph.poses[:, :2]).query(np.stack([X.ravel(), Y.ravel()], 1))
        sims = node_sims[nearest].reshape(X.shape).astype(np.float32)
        return FakeHeatmap(xs, ys, sims, float(height), float(resolution))

    def traversal_points(self, site_id, level_name):
        return self.maps[(site_id, level_name)].traversal

    # -- the answer, in the service's JSON shape
    def answer(self, request: dict) -> dict:
        m = self.maps[(request["site_id"], request["start"]["level_name"])]
        lv = m.level
        text = request["goal"]["text"]
        sims = self.node_similarities(m.site, lv, text)
        start = pose_from_json(request["start"]["pose"])
        P = m.graph.poses
        s_node = int(np.argmin(np.linalg.norm(P[:, :3] - start[:3], axis=1)))
        g_node = int(np.argmax(sims))
        G = nx.Graph()
        G.add_nodes_from(range(len(P)))
        for e, (u, v) in enumerate(m.graph.edges):
            G.add_edge(int(u), int(v), e=e)
        route = nx.shortest_path(G, s_node, g_node)
        wps = [start[:3]]
        for a, b in zip(route[:-1], route[1:]):
            pl = m.graph.polylines[G[a][b]["e"]]
            pl = pl if a < b else pl[::-1]
            wps.extend(pl[1:] if len(wps) > 1 else pl)
        wps = np.array(wps)
        goal_pos = P[g_node, :3] + self.goal_offset
        goal_yaw = float(yaw_from_camera_quat(P[g_node, 3:])) + 0.4
        goal_q = camera_quat_from_yaw(goal_yaw)
        fine = np.linspace(P[g_node, :3], goal_pos, 4)

        def pose(p, q):
            return {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                    "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}

        def on_level(p, q, yaw):
            return {"level_name": lv, "pose": pose(p, q), "yaw": float(yaw)}

        def ground(p):
            return np.array([p[0], p[1], float(m.elevation)])

        def placed(p, q):  # the answer's shape: base_link pose on the ground + the camera pose
            yaw = float(yaw_from_camera_quat(np.asarray(q)))
            return {**on_level(ground(p), base_quat_from_yaw(yaw), yaw), "camera_pose": pose(p, q)}

        k = int(request.get("options", {}).get("top_k", 5))
        top = np.argsort(-sims)[:k]
        out = {
            "query_id": uuid.uuid4().hex,
            "site_id": m.site,
            "level_name": lv,
            "goal": {**placed(goal_pos, goal_q), "score": float(sims[g_node]), "kappa": 42.5, "node_id": g_node},
            "candidates": [{"node_id": int(i), **placed(P[i, :3], P[i, 3:]),
                            "score": float(sims[i]), "kappa": 10.0 + i} for i in top],
            "coarse_path": {"level_name": lv,
                            "nodes": [{"node_id": int(i), **placed(P[i, :3], P[i, 3:])} for i in route],
                            "waypoints": [on_level(ground(w), base_quat_from_yaw(0.0), 0.0) for w in wps],
                            "length_m": float(np.linalg.norm(np.diff(wps, axis=0), axis=1).sum())},
            "fine_path": {"level_name": lv, "poses": [placed(p, goal_q) for p in fine],
                          "length_m": float(np.linalg.norm(goal_pos - P[g_node, :3]))},
            "scores": {"best_node": float(sims[g_node])},
            "timing_ms": {"text_embed": 1.0, "coarse": 2.0, "fine": 3.0, "total": 6.0},
            "simulated": True,
        }
        if self.node_scores_in_response and request.get("options", {}).get("return_node_scores"):
            out["node_scores"] = [float(s) for s in sims]
        return out


class MinimalBackend:
    """Only the four required methods (no similarities, heatmap or traversal)."""

    def __init__(self, inner: FakeBackend):
        self.inner = inner
        self.list_sites, self.get_map = inner.list_sites, inner.get_map
        self.query, self.subscribe = inner.query, inner.subscribe


class HeadlessClient:
    """A browser stand-in for Python-only tests: opens viser's websocket (its subprotocol) and
    sends one camera message, so the server makes a real ``ClientHandle`` — and the viewer a
    session with its own GUI and scene. Incoming messages are read and dropped."""

    def __init__(self, url: str) -> None:
        import msgspec
        import viser
        from viser._messages import ViewerCameraMessage
        from websockets.sync.client import connect

        self.ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"],
                          max_size=None, open_timeout=10)
        cam = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -30.0, 30.0), fov=0.9, near=0.01,
                                  far=1000.0, image_height=800, image_width=1280, look_at=(0.0, 0.0, 0.0),
                                  up_direction=(0.0, 0.0, 1.0))
        self.ws.send(msgspec.msgpack.encode(cam.as_serializable_dict()))
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self) -> None:
        try:
            for _ in self.ws:
                pass
        except Exception:  # noqa: BLE001 - closed
            pass

    def close(self) -> None:
        self.ws.close()
        self._reader.join(timeout=5)
