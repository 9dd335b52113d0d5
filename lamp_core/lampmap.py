"""A loaded map of one level: the language field plus the sparse topological graph."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .geometry import canonicalize_quat, camera_quat_from_yaw
from .planner import Planner, PlannerConfig, QueryResult, camera_pitch


@dataclass
class Heatmap:
    xs: np.ndarray  # [W] cell centres (m)
    ys: np.ndarray  # [H]
    sims: np.ndarray  # [H, W] best cosine over headings at each cell
    height: float  # z (m) of the evaluated camera positions
    resolution: float  # cell size (m)


class LampMap:
    """One level's implicit language map ``M = {F, G}``.

    ``meta`` is the bundle's ``bundle.json``. Thread-safe for concurrent queries.
    """

    def __init__(self, meta: dict[str, Any], field, graph, *, explicit: np.ndarray | None = None,
                 traversal: np.ndarray | None = None, path: Path | None = None,
                 planner_config: PlannerConfig | None = None):
        self.meta = meta
        self.field = field.eval()
        self.graph = graph
        self.explicit = explicit
        """Capture embeddings at the sampled nodes ``[K, d]`` (explicit baseline; evaluation only)."""
        self.traversal = traversal
        """Downsampled positions of the full traversal ``[T, 3]`` (display only)."""
        self.path = path
        self.site: str = meta["site"]
        self.level: str = meta["level"]
        self.elevation: float = float(meta.get("elevation", 0.0))
        self.encoder_id: str = meta["encoder"]
        self.dim: int = int(meta["embedding_dim"])
        self.simulated: bool = bool(meta.get("simulated", False))
        self.random_weights: bool = bool(meta.get("random_weights", False))
        self.map_id: str = meta.get("map_id", "")
        self.rig_offsets: list[float] = list(meta.get("rig", {}).get("heading_offsets_rad", [0.0]))
        """Heading offsets between the cameras of one robot pose in the capture (rad)."""
        # Query settings are the code's (or the caller's), not the bundle's: a bundle holds data only.
        self._planner_config = planner_config or PlannerConfig()
        self._lock = threading.Lock()
        self._planner: Planner | None = None

    # ------------------------------------------------------------------
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pts = self.graph.poses[:, :3]
        if self.traversal is not None and len(self.traversal):
            pts = np.concatenate([pts, self.traversal], 0)
        return pts.min(0), pts.max(0)

    def node_embeddings(self) -> tuple[np.ndarray, np.ndarray]:
        """Field output at every sampled node: ``(mu [K, d], kappa [K])``, computed once."""
        return self.planner.node_mu, self.planner.node_kappa

    @property
    def planner(self) -> Planner:
        if self._planner is None:
            with self._lock:
                if self._planner is None:
                    mu, kappa = self.field.predict(self.graph.poses)
                    self._planner = Planner(self.field, self.graph, mu, kappa, self._planner_config,
                                            visited=self.traversal, rig_offsets=self.rig_offsets,
                                            found_calibration=self.meta.get("found_calibration"))
        return self._planner

    @property
    def planner_config(self) -> PlannerConfig:
        return self._planner_config

    def query(self, goal: np.ndarray, start_pose: np.ndarray, *, top_k: int | None = None,
              config: PlannerConfig | None = None, **options) -> QueryResult:
        cfg = config or self._planner_config
        if top_k is not None or options:
            cfg = cfg.replace(top_k=top_k, **options)
        return self.planner.query(goal, start_pose, cfg)

    def node_similarities(self, goal: np.ndarray) -> np.ndarray:
        return self.planner.node_similarities(goal)

    def similarity_grid(self, goal: np.ndarray, height: float | None = None, resolution: float = 1.0,
                        max_cells: int = 40000, headings: int = 8) -> Heatmap:
        """Best cosine over ``headings`` camera headings at each cell of a grid over the level.

        The grid is coarsened (resolution raised) until it has at most ``max_cells`` cells.
        Cameras are at ``height`` (default: the median node height) with the median node pitch.
        """
        z = self.planner.check_goal(goal)
        lo, hi = self.bounds()
        res = float(resolution)
        if not np.isfinite(res) or res <= 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        span = np.maximum(hi[:2] - lo[:2], res)
        while np.prod(np.ceil(span / res)) > max_cells:
            res *= 1.25
        nx_, ny_ = (np.ceil(span / res).astype(int))
        xs = lo[0] + (np.arange(nx_) + 0.5) * res
        ys = lo[1] + (np.arange(ny_) + 0.5) * res
        h = float(np.median(self.graph.poses[:, 2])) if height is None else float(height)
        pitch = float(np.median(camera_pitch(self.graph.poses[:, 3:])))
        yaws = np.arange(headings) * 2 * np.pi / headings
        quats = camera_quat_from_yaw(yaws, np.full(headings, pitch))  # [Y, 4]
        X, Y = np.meshgrid(xs, ys)  # [H, W]
        pos = np.stack([X.ravel(), Y.ravel(), np.full(X.size, h)], 1)
        P = np.concatenate([np.repeat(pos, headings, 0), np.tile(quats, (len(pos), 1))], 1)
        P[:, 3:] = canonicalize_quat(P[:, 3:])
        mu, _ = self.field.predict(P)
        sims = (mu @ z).reshape(len(pos), headings).max(1).reshape(ny_, nx_)
        return Heatmap(xs=xs, ys=ys, sims=sims.astype(np.float32), height=h, resolution=res)

    def summary(self) -> dict[str, Any]:
        lo, hi = self.bounds()
        return {
            "site": self.site, "level": self.level, "elevation_m": self.elevation,
            "encoder": self.encoder_id, "embedding_dim": self.dim,
            "node_count": self.graph.num_nodes, "edge_count": self.graph.num_edges,
            "bounds": {"min": lo.tolist(), "max": hi.tolist()},
            "simulated": self.simulated, "map_id": self.map_id,
        }

