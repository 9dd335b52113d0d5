"""A site: its spec, one map per level, the joined graph, and the cross-level search
(see :mod:`lamp_core.site`)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..driven import edge_ends, to_end
from ..errors import QueryError
from ..geometry import camera_quat_from_yaw
from .joined import JoinedGraph
from .spec import DoorPose, SiteConfig, SiteError, SiteLevel, SiteSpec, load_site_file, write_site_file

@dataclass
class Leg:
    """The part of a route on one level."""

    level: str
    nodes: list[int]
    """Local graph nodes driven, in order."""
    waypoints: np.ndarray
    """``[P, 3]`` positions: the leg's entry (start or arrival door), the traversed polylines,
    the exit (departure door); on the goal level the planner's coarse waypoints."""
    length_m: float
    result: Any = None
    """The goal level's :class:`~lamp_core.planner.QueryResult` (fine path, goal); None elsewhere."""


@dataclass
class Transition:
    type: str
    id: str
    from_level: str
    to_level: str
    cost_m: float
    from_pose: DoorPose
    to_pose: DoorPose

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.type, "id": self.id, "from_level": self.from_level, "to_level": self.to_level,
                "cost_m": self.cost_m, "from_pose": self.from_pose.to_dict(), "to_pose": self.to_pose.to_dict()}


@dataclass
class SiteQueryResult:
    goal_level: str
    start_level: str
    result: Any
    """The goal level's QueryResult (goal pose, candidates, fine path, node scores)."""
    legs: list[Leg]
    transitions: list[Transition]
    level_scores: dict[str, float]
    """Best coarse cosine of the goal on every level."""
    route_cost_m: float
    """Driven metres of every leg plus the transitions' costs."""
    timing_ms: dict[str, float] = field(default_factory=dict)


def _dedupe(points: np.ndarray) -> np.ndarray:
    if len(points) < 2:
        return points
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
    return points[keep]


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0


class Site:
    """A multi-level site: its spec, one :class:`~lamp_core.lampmap.LampMap` per level, the
    joined graph. Thread-safe for concurrent queries (the maps are; the caches are dicts of
    immutable results).

    A map without a site file is queried as a one-level site (:meth:`single`): the one door of
    ``lamp_core.query.run_query`` for a bundle, a site file, the CLI, the service and the viewer.
    """

    def __init__(self, spec: SiteSpec, maps: dict[str, Any], config: SiteConfig | None = None, *,
                 from_file: bool = True):
        self.spec, self.config = spec, config or SiteConfig()
        self.from_file = bool(from_file)
        """The site has a site file (levels, lifts, stairs); False for :meth:`single`."""
        extra = sorted(set(maps) - set(spec.levels))
        if extra:
            raise SiteError(f"a map is loaded for level {extra[0]!r}, which the site file does not declare "
                            f"(levels: {', '.join(spec.levels)})", file=spec.source, entry="levels", field=extra[0])
        for lv, m in maps.items():
            if getattr(m, "site", spec.site) != spec.site:
                raise SiteError(f"the map of level {lv!r} belongs to site {m.site!r}, not {spec.site!r}",
                                file=spec.source, entry=f"levels.{lv}", field="bundle")
        encs = {(m.encoder_id, int(m.dim)) for m in maps.values()}
        if len(encs) > 1:
            listed = ", ".join(f"{lv}: {m.encoder_id} ({m.dim}-d)" for lv, m in maps.items())
            raise SiteError(f"a site needs one encoder for all its levels; found {listed}", file=spec.source,
                            entry="levels", field="bundle", code="ENCODER_MISMATCH")
        self.maps = maps
        self.levels = spec.level_names_by_elevation()
        self.encoder_id: str
        self.dim: int
        self.encoder_id, self.dim = next(iter(encs)) if encs else ("", 0)
        # A site file's doors are checked against the maps at load; a one-level site has none.
        self._joined = JoinedGraph(spec, {lv: m.graph for lv, m in maps.items()}, self.config) if from_file else None
        self._door_poses: dict[tuple, np.ndarray] = {}

    @classmethod
    def single(cls, lamp_map: Any) -> "Site":
        """The one-level site of a map without a site file (made once per map and kept on it)."""
        hit = getattr(lamp_map, "_one_level_site", None)
        if hit is None:
            lv = lamp_map.level
            spec = SiteSpec(site=lamp_map.site, levels={lv: SiteLevel(lv, float(lamp_map.elevation))},
                            source=f"<map {lamp_map.site}/{lv}>")
            hit = cls(spec, {lv: lamp_map}, from_file=False)
            lamp_map._one_level_site = hit
        return hit

    @property
    def joined(self) -> JoinedGraph:
        if self._joined is None:
            self._joined = JoinedGraph(self.spec, {lv: m.graph for lv, m in self.maps.items()}, self.config)
        return self._joined

    @property
    def site_id(self) -> str:
        return self.spec.site

    def elevation(self, level: str) -> float:
        return self.spec.levels[level].elevation

    def check_level(self, level: str | None) -> str:
        if not self.from_file and level is not None and level not in self.maps:
            raise QueryError(f"this map is level {self.levels[0]!r}, the start is on {level!r}", code="UNKNOWN_LEVEL",
                             pointer="/start/level_name")
        if level is None:
            if len(self.levels) > 1:
                raise QueryError(f"site {self.site_id!r} has {len(self.levels)} levels ({', '.join(self.levels)}): "
                                 f"give the start's level_name", code="UNKNOWN_LEVEL", pointer="/start/level_name")
            return self.levels[0]
        if level not in self.maps:
            raise QueryError(f"site {self.site_id!r} has no level {level!r}; levels: {', '.join(self.levels)}",
                             code="UNKNOWN_LEVEL", pointer="/start/level_name")
        return level

    def level_scores(self, z: np.ndarray) -> dict[str, float]:
        """Best coarse score of unit ``z [d]`` on every level (``Planner.best_coarse_score``: what
        each level's coarse stage maximises)."""
        return {lv: self.maps[lv].planner.best_coarse_score(z) for lv in self.levels}

    def door_start_pose(self, level: str, pose: DoorPose) -> np.ndarray:
        """A camera pose ``[7]`` at a door: the level's median camera height, facing the door's yaw
        (cached: doors are few)."""
        key = (level, pose.x, pose.y, pose.yaw)
        hit = self._door_poses.get(key)
        if hit is None:
            z = float(np.median(self.maps[level].graph.poses[:, 2]))
            hit = np.concatenate([[pose.x, pose.y, z], camera_quat_from_yaw(float(pose.yaw))])
            self._door_poses[key] = hit
        return hit.copy()

    def query(self, goal: np.ndarray, start_pose: np.ndarray, start_level: str | None = None, *,
              allow_stairs: bool | None = None, plan=None, **options) -> SiteQueryResult:
        """Answer a goal embedding from ``start_pose`` (``[7]``, camera convention) on ``start_level``.

        ``options`` go to the planner of each level searched; ``plan(lamp_map, z, start_pose,
        **options) -> QueryResult`` replaces ``LampMap.query`` (the service's hook)."""
        t0 = time.perf_counter()
        plan = plan or (lambda m, z_, s_, **o: m.query(z_, s_, **o))
        lv0 = self.check_level(start_level)
        allow = self.config.allow_stairs if allow_stairs is None else bool(allow_stairs)
        m0 = self.maps[lv0]
        z = m0.planner.check_goal(goal)
        start = np.asarray(start_pose, dtype=np.float64).reshape(-1)
        if start.shape[0] != 7 or not np.all(np.isfinite(start)):
            raise QueryError("start pose must be 7 finite numbers [tx,ty,tz,qx,qy,qz,qw]", code="BAD_POSE",
                             pointer="/start/pose")
        # Which level holds the goal: asked only of a site file (a one-level map has one answer).
        scores = self.level_scores(z) if self.from_file else {}
        goal_lv = max(self.levels, key=lambda lv: (scores[lv], lv == lv0)) if scores else lv0
        t1 = time.perf_counter()
        if goal_lv == lv0:
            # The planner normalises the goal itself. A one-level map hands it on as received, as a map
            # query always did; a site file's search keeps its own normalised z, as it always did.
            # Normalising a unit float32 vector once more moves its last bit, and the answer with it:
            # measured with benchmarks/answer_snapshot.py (either single choice changed 1 of 56 answers).
            res = plan(m0, goal if not self.from_file else z, start, **options)
            leg = Leg(lv0, list(res.coarse_nodes), np.asarray(res.coarse_waypoints), float(res.coarse_length_m), res)
            t2 = time.perf_counter()
            return SiteQueryResult(goal_lv, lv0, res, [leg], [], scores, float(res.length_m),
                                   {"levels": (t1 - t0) * 1e3, "route": (t2 - t1) * 1e3, **res.timing_ms})
        J = self.joined
        # The start lies on the driven graph of its level, on a node or mid-edge: leave by the edge end
        # from which the goal level is reached more cheaply.
        sp = m0.planner.locate(start[:3])
        tried = []
        for end, along in edge_ends(m0.planner.locator, sp):
            d_, p_ = J.shortest_paths(J.node(lv0, end), allow)
            tried.append((end, along, d_, p_))
        dist = np.min([along + d_ for _, along, d_, _ in tried], axis=0)
        # Arrivals: portals of the goal level entered by a ride (their predecessor is a portal of
        # another level), not those merely walked to after arriving.
        arrivals = [J.portal_base + i for i, p in enumerate(J.portals)
                    if p.level == goal_lv and any(np.isfinite(d_[J.portal_base + i]) and
                                                  p_[J.portal_base + i] >= J.portal_base for _, _, d_, p_ in tried)]
        if not arrivals:
            hint = "" if allow else " (stairs are not allowed: set allow_stairs to use them)"
            raise QueryError(f"the goal is on level {goal_lv!r} but no lift, ramp or stairs connects level "
                             f"{lv0!r} to it{hint}", code="NO_VALID_ROUTE")
        goal_map = self.maps[goal_lv]
        if len(arrivals) > 1:
            # Which arrival is best depends on where the goal is: ask the goal level coarsely first.
            probe = plan(goal_map, z, self.door_start_pose(goal_lv, J.portals[arrivals[0] - J.portal_base].pose),
                         **{**options, "fine": False})
            g = J.node(goal_lv, probe.goal_node)
            dg, _ = J.shortest_paths(g, allow)
            arrival = min(arrivals, key=lambda a: dist[a] + dg[a])
        else:
            arrival = arrivals[0]
        end, along, _, _ = min(tried, key=lambda t: t[1] + t[2][arrival])
        path = J.path(J.node(lv0, end), arrival, allow)
        # the start, then along its edge to the end it leaves by
        entry = np.concatenate([np.asarray(start[None, :3], dtype=np.float64),
                                to_end(m0.planner.locator, m0.graph.polylines, sp, end)], 0)
        legs, transitions = self._split(path, entry, lv0)
        apose = J.portals[arrival - J.portal_base].pose
        res = plan(goal_map, z, self.door_start_pose(goal_lv, apose), **options)
        wp = np.asarray(res.coarse_waypoints, dtype=np.float64)
        wp = np.concatenate([[[apose.x, apose.y, wp[0, 2]]], wp[1:]], 0) if len(wp) else wp
        legs.append(Leg(goal_lv, list(res.coarse_nodes), wp, _length(wp), res))
        t2 = time.perf_counter()
        cost = sum(lg.length_m for lg in legs) + float(res.fine_length_m) + sum(t.cost_m for t in transitions)
        return SiteQueryResult(goal_lv, lv0, res, legs, transitions, scores, cost,
                               {"levels": (t1 - t0) * 1e3, "route": (t2 - t1) * 1e3, **res.timing_ms})

    def _split(self, path: list[int], entry: np.ndarray, lv0: str) -> tuple[list[Leg], list[Transition]]:
        """Legs (all but the goal level's) and transitions of a joined-graph path that ends at
        the arrival portal on the goal level; ``entry [k, 3]`` is how the first leg reaches the
        path's first node (the start, then along its edge)."""
        J = self.joined
        legs: list[Leg] = []
        transitions: list[Transition] = []
        cur_lv, cur_nodes = lv0, []
        entry = np.asarray(entry, dtype=np.float64).reshape(-1, 3)
        i = 0
        while i < len(path):
            lv, local, portal = J.locate(path[i])
            if portal is None:
                assert local is not None  # a map node has its local index
                cur_nodes.append(int(local))
                i += 1
                continue
            # A portal: the leg on cur_lv ends here; the next path node is the matching portal.
            nxt = J.locate(path[i + 1])[2] if i + 1 < len(path) else None
            if nxt is None or nxt.level == portal.level:
                i += 1  # entering/leaving a door from its own level (its link edge)
                continue
            legs.append(self._leg(cur_lv, cur_nodes, entry, portal.pose))
            w = next(w for a, b, w, _, _ in J.transition_edges if {a, b} == {path[i], path[i + 1]})
            transitions.append(Transition(portal.kind, portal.id, portal.level, nxt.level, float(w),
                                          portal.pose, nxt.pose))
            cur_lv, cur_nodes = nxt.level, []
            m = self.maps[cur_lv]
            entry = np.array([[nxt.pose.x, nxt.pose.y, float(np.median(m.graph.poses[:, 2]))]])
            i += 2
        if cur_nodes:  # a pass over an intermediate level that ends at the arrival portal
            legs.append(self._leg(cur_lv, cur_nodes, entry, None))
        return legs, transitions

    def _leg(self, level: str, nodes: list[int], entry: np.ndarray, exit_pose: DoorPose | None) -> Leg:
        p = self.maps[level].planner
        pts = [entry]
        if nodes:
            pts.append(p.route_polyline(nodes))
        if exit_pose is not None:
            zz = float(pts[-1][-1, 2])
            pts.append(np.array([[exit_pose.x, exit_pose.y, zz]]))
        wp = _dedupe(np.concatenate(pts, 0))
        return Leg(level, nodes, wp, _length(wp))


def load_site(path: str | os.PathLike, *, config: SiteConfig | None = None, device: str = "cpu") -> Site:
    """Load a site file and every level's bundle it names."""
    from ..bundle import load_bundle  # late: a loaded map pulls in torch; a site file alone does not

    spec = load_site_file(path)
    maps = {}
    for lv in spec.levels:
        b = spec.bundle_path(lv)
        if b is None:
            raise SiteError("no bundle given for the level (needed to load the site from the file)",
                            file=spec.source, entry=f"levels.{lv}", field="bundle")
        if not (b / "bundle.json").is_file():
            raise SiteError(f"bundle {b} does not exist (build it with `lamp build`)", file=spec.source,
                            entry=f"levels.{lv}", field="bundle")
        maps[lv] = load_bundle(b, device=device)
    return Site(spec, maps, config)


def build_site(source: str | os.PathLike, out_dir: str | os.PathLike, *, preset: str | None = None,
               progress: bool = False, device: str = "cpu", **build_kwargs) -> tuple[Path, dict[str, Any]]:
    """Build every level's capture of a site file (``levels.<name>.capture``, default the
    directory ``<name>`` beside the file) into ``out_dir/<level>`` and write
    ``out_dir/site.yaml`` naming the bundles. Returns ``(site file, {level: build report})``."""
    from dataclasses import replace as dc_replace

    # late: building imports training (torch); querying a site never needs it
    from ..build import BuildConfig, build_map
    from ..capture import read_capture

    spec = load_site_file(source)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    reports: dict[str, Any] = {}
    levels = {}
    for lv in spec.level_names_by_elevation():
        cap_dir = spec.bundle_path(lv, "capture") or (spec.root or Path(".")) / lv
        cap = read_capture(cap_dir)
        if cap.site != spec.site or cap.level != lv:
            raise SiteError(f"the capture {cap_dir} is of {cap.site}/{cap.level}, not {spec.site}/{lv}",
                            file=spec.source, entry=f"levels.{lv}", field="capture")
        if abs(float(cap.elevation) - spec.levels[lv].elevation) > 1e-6:
            raise SiteError(f"the capture {cap_dir} says elevation {cap.elevation}, the site file "
                            f"{spec.levels[lv].elevation}", file=spec.source, entry=f"levels.{lv}", field="elevation")
        cfg = BuildConfig.preset(preset or cap.meta.get("preset") or "default")
        bundle, rep = build_map(cap, cfg, out / lv, progress=progress, device=device, **build_kwargs)
        reports[lv] = rep
        levels[lv] = dc_replace(spec.levels[lv], bundle=lv, capture=None)
    built = SiteSpec(site=spec.site, levels=levels, lifts=spec.lifts, stairs=spec.stairs,
                     robot_speed_mps=spec.robot_speed_mps, source=str(out / "site.yaml"), root=out)
    from ..graph import TopoGraph  # late, with the build above (networkx)

    JoinedGraph(built, {lv: TopoGraph.load(out / lv / "graph.npz") for lv in levels})  # doors on the maps
    return write_site_file(built, out / "site.yaml"), reports
