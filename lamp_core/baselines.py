"""The node-based explicit baseline: an embedding stored at every sampled graph node.

Same graph, same nodes, same A* as the implicit map; the goal is simply the pose of the
node whose stored embedding (the capture's embedding of that camera) is most similar to
the goal. This is the "explicit language map" the paper compares against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .errors import QueryError


@dataclass
class BaselineResult:
    goal_pose: np.ndarray  # [7]
    goal_node: int
    goal_score: float
    coarse_nodes: list[int]
    length_m: float
    timing_ms: float


class ExplicitNodeMap:
    """Explicit map over the sampled nodes of a :class:`lamp_core.lampmap.LampMap`."""

    def __init__(self, lamp_map, node_embeddings: np.ndarray | None = None):
        emb = lamp_map.explicit if node_embeddings is None else node_embeddings
        if emb is None:
            raise QueryError("bundle has no explicit node embeddings (explicit.npy)", code="NO_BASELINE")
        emb = np.asarray(emb, dtype=np.float32)
        self.emb = emb / np.linalg.norm(emb, axis=1, keepdims=True)  # [K, d]
        self.map = lamp_map
        self.planner = lamp_map.planner

    def nbytes(self) -> int:
        return int(self.emb.nbytes)

    def query(self, goal: np.ndarray, start_pose: np.ndarray) -> BaselineResult:
        t0 = time.perf_counter()
        z = self.planner.check_goal(goal)
        sims = self.emb @ z
        best = int(np.argmax(sims))
        start = self.planner.nearest_node(np.asarray(start_pose)[:3])
        nodes = self.planner.route(start, best)
        pts = np.concatenate([np.asarray(start_pose)[None, :3], self.planner.route_polyline(nodes)], 0)
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        return BaselineResult(self.map.graph.poses[best].copy(), best, float(sims[best]), nodes, length,
                              (time.perf_counter() - t0) * 1e3)
