"""A loaded map of one level: the language field plus the sparse topological graph."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .grid import FieldGrid, GridCache, GridConfig, GridSpec, grid_spec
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
                 planner_config: PlannerConfig | None = None,
                 keyframes: tuple[np.ndarray, np.ndarray] | None = None, atoms: np.ndarray | None = None):
        self.meta = meta
        self.field = field.eval()
        self.graph = graph
        self.explicit = explicit
        """Capture embeddings at the sampled nodes ``[K, d]`` (explicit baseline; evaluation only)."""
        self.traversal = traversal
        """Downsampled positions of the full traversal ``[T, 3]`` (display only)."""
        if keyframes is not None:  # held at the bundle's precision, shared with the planner (no float32 copy)
            keyframes = (keyframes[0], np.ascontiguousarray(keyframes[1], dtype=np.float16))
        self.keyframes = keyframes
        """The keyframe memory ``(poses [M, 7], unit embeddings [M, d] float16)`` or None (lamp_core.keyframes)."""
        self.atoms = atoms
        """The site atoms ``[A, d]`` (unit rows) or None (lamp_core.atoms)."""
        self.path = path
        self.floorplan = None
        """The level's floor plan (:class:`lamp_core.floorplan.FloorPlan`, a Nav2 map) or None."""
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
        self.grid_config = GridConfig()
        """Limits of heatmap grids (:meth:`configure_grids` changes them)."""
        self._grids = GridCache(self.grid_config.cache_bytes)
        self._pitch: float | None = None
        self._lock = threading.Lock()
        self._planner: Planner | None = None

    # ------------------------------------------------------------------
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pts = self.graph.poses[:, :3]
        if self.traversal is not None and len(self.traversal):
            pts = np.concatenate([pts, self.traversal], 0)
        return pts.min(0), pts.max(0)

    def node_embeddings(self) -> tuple[np.ndarray, np.ndarray]:
        """Field output at every sampled node: ``(mu [K, d], kappa [K])``. The means are evaluated on
        each call and not kept (``[K, d]`` float32: 49 MB on a city level; evaluation only); κ is the
        planner's."""
        mu, _ = self.field.predict(self.graph.poses)
        return mu, self.planner.node_kappa

    @property
    def planner(self) -> Planner:
        """The level's planner, built on first use. Its coarse index is a cache file in the bundle's
        directory (``path``), shared by every process that loads the bundle (``lamp_core.coarse_cache``)."""
        if self._planner is None:
            with self._lock:
                if self._planner is None:
                    self._planner = Planner(self.field, self.graph, None, None, self._planner_config,
                                            visited=self.traversal, rig_offsets=self.rig_offsets,
                                            found_calibration=self.meta.get("found_calibration"),
                                            keyframes=self.keyframes, atoms=self.atoms,
                                            coarse_cache_dir=self.path)
        return self._planner

    def resident_breakdown(self) -> dict[str, int]:
        """Bytes this level holds in RAM, by part: ``planner`` (everything it answers with, its route
        cache at its bound: the field's weights, the graph, the coarse index, trees, keyframes; 0 before the first query or
        :attr:`planner`), ``coarse_index`` (its part of ``planner``), ``coarse_index_shared`` (the part
        of ``coarse_index`` mapped from a cache file: one page-cache copy for every worker),
        ``heatmap_grids`` (the grid cache), ``other`` (what else the map holds: floor plan,
        traversal, keyframes as loaded, explicit baseline) and ``total``. Arrays held twice count once."""
        from .baselines import resident_nbytes, RAM_SKIP_ATTRS

        seen: set[int] = set()

        def count(obj: Any) -> int:
            return resident_nbytes(obj, seen, skip=RAM_SKIP_ATTRS, modules=True)

        out = {"planner": 0, "coarse_index": 0, "coarse_index_shared": 0}
        if self._planner is not None:
            ix = self._planner.index
            out["coarse_index"] = ix.nbytes()
            out["coarse_index_shared"] = ix.nbytes() if ix.how in ("mapped", "built") else 0
            # the route cache counted at its bound: it grows with the starts asked after this count
            out["planner"] = count(self._planner) + self._planner.route_cache_reserve
        out["heatmap_grids"] = count(self._grids)
        out["other"] = count(self)
        out["total"] = out["planner"] + out["heatmap_grids"] + out["other"]
        return out

    def resident_nbytes(self) -> int:
        """Bytes this level holds in RAM (``resident_breakdown()["total"]``), for memory budgets."""
        return self.resident_breakdown()["total"]

    @property
    def planner_config(self) -> PlannerConfig:
        return self._planner_config

    def query(self, goal: np.ndarray, start_pose: np.ndarray, *, top_k: int | None = None,
              config: PlannerConfig | None = None, **options) -> QueryResult:
        cfg = config or self._planner_config
        if top_k is not None or options:
            cfg = cfg.replace(top_k=top_k, **options)
        return self.planner.query(goal, start_pose, cfg)

    def query_batch(self, items: list[tuple[np.ndarray, np.ndarray, dict[str, Any]]]) -> list[Any]:
        """Answer ``(goal, start_pose, options)`` queries together (options as for :meth:`query`);
        each slot holds its ``QueryResult`` or the exception of that query alone."""
        cfgs: list[Any] = []
        for _, _, options in items:
            try:
                top_k = options.get("top_k")
                rest = {k: v for k, v in options.items() if k not in ("top_k", "config")}
                cfg = options.get("config") or self._planner_config
                cfgs.append(cfg.replace(top_k=top_k, **rest) if top_k is not None or rest else cfg)
            except Exception as e:  # noqa: BLE001 - a bad option fails its own query
                cfgs.append(e)
        ok = [i for i, c in enumerate(cfgs) if not isinstance(c, BaseException)]
        answers = self.planner.query_batch([(items[i][0], items[i][1], cfgs[i]) for i in ok])
        out: list[Any] = list(cfgs)
        for i, res in zip(ok, answers):
            out[i] = res
        return out

    def node_similarities(self, goal: np.ndarray) -> np.ndarray:
        return self.planner.node_similarities(goal)

    def configure_grids(self, cfg: GridConfig) -> None:
        """Set the heatmap grid limits (empties the grid cache)."""
        self.grid_config = cfg
        self._grids = GridCache(cfg.cache_bytes)

    def grid_stats(self) -> dict[str, Any]:
        """Grids cached for heatmaps: count, bytes, budget, hits and misses."""
        return self._grids.stats()

    def grid_spec(self, height: float | None = None, resolution: float = 1.0, max_cells: int = 40000,
                  headings: int | None = None, max_bytes: int | None = None) -> GridSpec:
        """The heatmap grid a request gets: coarsened until it has at most ``max_cells`` cells
        and its cached field values fit ``max_bytes`` (default ``grid_config.max_bytes``)."""
        lo, hi = self.bounds()
        if self._pitch is None:
            self._pitch = float(np.median(camera_pitch(self.graph.poses[:, 3:])))
        h = float(np.median(self.graph.poses[:, 2])) if height is None else float(height)
        cfg = self.grid_config
        return grid_spec(lo, hi, resolution=resolution, max_cells=max_cells, dim=self.dim, height=h,
                         pitch=self._pitch, headings=headings or cfg.headings,
                         max_bytes=max_bytes or cfg.max_bytes)

    def field_grid(self, spec: GridSpec) -> FieldGrid:
        """The field's means on ``spec``'s grid, from the cache (evaluated on a miss)."""
        return self._grids.get(spec, lambda s: FieldGrid.evaluate(self.field, s))

    def similarity_grid(self, goal: np.ndarray, height: float | None = None, resolution: float = 1.0,
                        max_cells: int = 40000, headings: int | None = None,
                        max_bytes: int | None = None) -> Heatmap:
        """Best cosine over ``headings`` camera headings at each cell of a grid over the level.

        Cameras are at ``height`` (default: the median node height) with the median node
        pitch, turned to ``headings`` yaws (default ``grid_config.headings``). The grid is
        coarsened (see :meth:`grid_spec`); its field values are cached (:mod:`lamp_core.grid`),
        so only the first heatmap of a grid evaluates the field.
        """
        z = self.planner.check_goal(goal)
        spec = self.grid_spec(height, resolution, max_cells, headings, max_bytes)
        sims = self.field_grid(spec).similarity(z)
        return Heatmap(xs=spec.xs, ys=spec.ys, sims=sims, height=spec.height, resolution=spec.resolution)

