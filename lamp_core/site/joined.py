"""The graph joined across a site's levels: every level's sampled graph plus lift doors and stair
ends as nodes (see :mod:`lamp_core.site`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .spec import DoorPose, SiteConfig, SiteError, SiteSpec

@dataclass(frozen=True)
class Portal:
    """One node of the joined graph that is not a map node: a lift door or a stair end."""

    kind: str
    """``lift``, ``stairs`` or ``ramp``."""
    id: str
    level: str
    pose: DoorPose
    link_node: int
    """Nearest graph node (local index on ``level``)."""
    link_m: float


class JoinedGraph:
    """Every level's sampled graph plus lift and stair nodes, as one sparse graph.

    Global node index: level ``L``'s local node ``i`` is ``offset[L] + i``; portals follow all
    map nodes (``portal_base + p``). ``matrix(allow_stairs)`` is the symmetric cost matrix
    (metres; a lift ride's seconds times ``robot_speed_mps``).
    """

    def __init__(self, spec: SiteSpec, graphs: dict[str, Any], config: SiteConfig | None = None):
        cfg = config or SiteConfig()
        self.spec, self.config = spec, cfg
        self.speed = float(cfg.robot_speed_mps or spec.robot_speed_mps)
        self.levels = spec.level_names_by_elevation()
        missing = [lv for lv in self.levels if lv not in graphs]
        if missing:
            raise SiteError(f"level {missing[0]!r} has no map", file=spec.source, entry=f"levels.{missing[0]}")
        self.offset: dict[str, int] = {}
        n = 0
        rows, cols, vals = [], [], []
        self._trees: dict[str, cKDTree] = {}
        self._driven: dict[str, cKDTree] = {}
        self.node_xy: dict[str, np.ndarray] = {}
        for lv in self.levels:
            g = graphs[lv]
            self.offset[lv] = n
            adj = g.adjacency(weighted=True, eps=1e-9).tocoo()  # [K, K]
            rows.append(adj.row + n)
            cols.append(adj.col + n)
            vals.append(adj.data)
            xy = np.asarray(g.poses[:, :2], dtype=np.float64)
            self.node_xy[lv] = xy
            self._trees[lv] = cKDTree(xy)
            driven = [xy] + [np.asarray(pl, dtype=np.float64)[:, :2] for pl in g.polylines if len(pl)]
            self._driven[lv] = cKDTree(np.concatenate(driven, 0))
            n += g.num_nodes
        self.num_map_nodes = self.portal_base = n
        self.portals: list[Portal] = []
        self.transition_edges: list[tuple[int, int, float, str, str]] = []
        """``(portal a, portal b, cost m, type, id)`` between portals (global indices)."""
        for k, lift in enumerate(spec.lifts):
            ids = {lv: self._add_portal("lift", lift.id, lift.doors[lv], f"lifts[{k}] '{lift.id}'",
                                        f"doors.{lv}") for lv in lift.levels}
            for i, a in enumerate(lift.levels):
                for b in lift.levels[i + 1:]:
                    dz = spec.levels[a].elevation - spec.levels[b].elevation
                    self.transition_edges.append((ids[a], ids[b], lift.ride_s(dz) * self.speed, "lift", lift.id))
        for k, s in enumerate(spec.stairs):
            pa, pb = (self._add_portal(s.type, s.id, e, f"stairs[{k}] '{s.id}'", f"ends[{j}]")
                      for j, e in enumerate(s.ends))
            if s.robot_usable:
                self.transition_edges.append((pa, pb, s.length_m, s.type, s.id))
        self.num_nodes = n + len(self.portals)
        base = (np.concatenate(rows), np.concatenate(cols), np.concatenate(vals))
        links = [(self.portal_base + p, self.offset[pt.level] + pt.link_node, max(pt.link_m, 1e-9))
                 for p, pt in enumerate(self.portals)]
        self._mat: dict[bool, Any] = {}
        for allow in (False, True):
            r, c, v = [base[0]], [base[1]], [base[2]]
            extra = [(a, b, w) for a, b, w in links]
            extra += [(a, b, max(w, 1e-9)) for a, b, w, t, _ in self.transition_edges if t != "stairs" or allow]
            if extra:
                e = np.array(extra, dtype=np.float64)
                r += [e[:, 0].astype(np.int64), e[:, 1].astype(np.int64)]
                c += [e[:, 1].astype(np.int64), e[:, 0].astype(np.int64)]
                v += [e[:, 2], e[:, 2]]
            self._mat[allow] = coo_matrix((np.concatenate(v), (np.concatenate(r), np.concatenate(c))),
                                          shape=(self.num_nodes, self.num_nodes)).tocsr()
        self._sp_cache: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray]] = {}

    def _add_portal(self, kind: str, pid: str, pose: DoorPose, entry: str, field_: str) -> int:
        off, _ = self._driven[pose.level].query(pose.xy)
        if off > self.config.max_door_offset_m:
            raise SiteError(f"({pose.x:.2f}, {pose.y:.2f}) is off the map of level {pose.level!r}: the nearest "
                            f"place the robot drove is {off:.2f} m away (limit {self.config.max_door_offset_m} m, "
                            f"SiteConfig.max_door_offset_m)", file=self.spec.source, entry=entry, field=field_)
        d, i = self._trees[pose.level].query(pose.xy)
        self.portals.append(Portal(kind, pid, pose.level, pose, int(i), float(d)))
        return self.portal_base + len(self.portals) - 1

    def matrix(self, allow_stairs: bool = False):
        """Symmetric sparse cost matrix ``[N, N]`` (metres)."""
        return self._mat[bool(allow_stairs)]

    def node(self, level: str, local: int) -> int:
        return self.offset[level] + int(local)

    def locate(self, g: int) -> tuple[str, int | None, Portal | None]:
        """``(level, local node or None, portal or None)`` of global node ``g``."""
        if g >= self.portal_base:
            p = self.portals[g - self.portal_base]
            return p.level, None, p
        lv = max((lv for lv in self.levels if self.offset[lv] <= g), key=lambda lv: self.offset[lv])
        return lv, g - self.offset[lv], None

    def shortest_paths(self, start: int, allow_stairs: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Distance and predecessor ``[N]`` from global node ``start`` (cached)."""
        key = (int(start), bool(allow_stairs))
        hit = self._sp_cache.get(key)
        if hit is None:
            hit = dijkstra(self.matrix(allow_stairs), directed=False, indices=int(start), return_predecessors=True)
            if len(self._sp_cache) >= 256:
                self._sp_cache.clear()
            self._sp_cache[key] = hit
        return hit

    def path(self, start: int, goal: int, allow_stairs: bool = False) -> list[int]:
        dist, pred = self.shortest_paths(start, allow_stairs)
        if not np.isfinite(dist[goal]):
            return []
        out = [int(goal)]
        while out[-1] != start:
            out.append(int(pred[out[-1]]))
        return out[::-1]

    def lift_edges(self) -> list[tuple[str, str, str, float]]:
        """``(lift id, level a, level b, cost m)`` of every lift edge (tests, docs)."""
        return [(i, self.portals[a - self.portal_base].level, self.portals[b - self.portal_base].level, w)
                for a, b, w, t, i in self.transition_edges if t == "lift"]
