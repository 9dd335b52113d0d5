"""Multi-floor sites: the site file, the graph joined across levels, the cross-level query.

A **site file** (``lamp-site/1``, YAML or JSON; YAML is read with duplicate keys refused)
declares a site's levels and the transitions between them. Its shape follows Open-RMF's
building map (``levels`` by name with an ``elevation``; lifts list the levels they serve
and a door on each; all levels share one x-y origin), in metres and radians (REP 103)::

    format: lamp-site/1
    site: sim-building
    robot_speed_mps: 1.0          # converts a lift ride's seconds into metres of route cost
    levels:
      L1: {elevation: 0.0, bundle: bundles/L1}   # bundle: optional, relative to this file
      L2: {elevation: 4.0, bundle: bundles/L2}
    lifts:
      - id: LIFT-1
        levels: [L1, L2]          # the levels served
        doors:                    # the door on each served level: a base_link pose in map
          L1: {x: 3.0, y: 3.0, yaw: 0.0}
          L2: {x: 3.0, y: 3.0, yaw: 0.0}
        time_s: 30.0              # one ride: waiting, doors, acceleration
        travel_s_per_m: 1.0       # plus this many seconds per metre of elevation change
    stairs:
      - id: STAIR-1
        type: stairs              # stairs | ramp
        ends:
          - {level: L1, x: 54.0, y: 54.0, yaw: 0.0}
          - {level: L2, x: 54.0, y: 54.0, yaw: 0.0}
        length_m: 10.0            # walked length from end to end
        robot_usable: true        # false: no robot ever uses it

Lift and stair ids are unique across the file. **Stairs** are used by a route only when the
query (or fleet) sets ``allow_stairs`` (default false, most robots cannot climb them);
**ramps** are used whenever ``robot_usable``. Every error names the file, the entry
(``lifts[0] 'LIFT-1'``) and the field (``doors.L9``) — :class:`SiteError`.

The **joined graph** (:class:`JoinedGraph`) concatenates each level's sampled graph (edge
costs: traversed metres) and adds one node per lift door and stair end, linked to the
nearest graph node of its level (cost: the horizontal distance); the doors of one lift are
linked pairwise (cost: the ride's seconds times ``robot_speed_mps``), the two ends of a
stair or ramp by its ``length_m``. A door farther than ``max_door_offset_m`` from every
node of its level is *off the map* (an error at load).

A **site query** (:class:`Site.query`) scores the goal embedding on every level (one
encoder for the whole site, checked at load), takes the level whose best coarse score
(nodes at the rig's headings and edge support points, as the level's planner scores them)
is highest, and routes from the start on the joined graph. The answer has one **leg** per
level driven (its coarse path; the goal level's leg also its fine path) and the
**transitions** between legs (``{type: "lift", id, from_level, to_level}``). On the goal
level the level's own :class:`~lamp_core.planner.Planner` answers from the arrival door,
so the last leg is exactly a single-level query; a query whose goal is on its start level
is exactly the single-level query.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .config import require, require_positive
from .errors import LampError, QueryError
from .fsio import atomic_write_text

SITE_FORMAT = "lamp-site/1"
SITE_FILE_NAMES = ("site.yaml", "site.yml", "site.json")
"""Names looked for when a directory is given as a site."""
TRANSITION_TYPES = ("lift", "stairs", "ramp")


class SiteError(LampError, ValueError):
    """A bad site file or a site file that does not fit its maps. The message names the
    file, the entry and the field."""

    code = "BAD_SITE"

    def __init__(self, message: str, *, file: str | None = None, entry: str | None = None,
                 field: str | None = None, code: str | None = None):
        where = [w for w in (file, entry, f"field '{field}'" if field else None) if w]
        super().__init__(f"{': '.join(where)}: {message}" if where else message, code=code,
                         pointer=_json_pointer(entry, field))
        self.file, self.entry, self.field = file, entry, field


def _json_pointer(entry: str | None, field: str | None) -> str | None:
    """``lifts[0] 'LIFT-1'`` + ``doors.L2.x`` -> ``/lifts/0/doors/L2/x`` (RFC 6901, in the site document)."""
    import re

    parts = []
    for piece in (entry.split(" ")[0] if entry else None, field):
        if piece:
            parts += [p for p in re.split(r"[.\[\]]", piece) if p]
    return "/" + "/".join(p.replace("~", "~0").replace("/", "~1") for p in parts) if parts else None


# ------------------------------------------------------------------------------ config
@dataclass(frozen=True)
class SiteConfig:
    """How a site's levels are joined and queried."""

    robot_speed_mps: float | None = None
    """Speed (m/s) that converts a lift ride's time into metres of route cost; None takes the
    site file's ``robot_speed_mps`` (default 1.0)."""
    max_door_offset_m: float = 3.0
    """A lift door or stair end farther (horizontally) than this from every place the robot drove
    on its level (graph nodes and the traversed edge polylines) is off the map: the site does
    not load."""
    allow_stairs: bool = False
    """Default of the per-query ``allow_stairs``: routes may use stairs (ramps need no leave)."""

    def __post_init__(self) -> None:
        if self.robot_speed_mps is not None:
            require_positive(self, "robot_speed_mps")
        require_positive(self, "max_door_offset_m")
        require(isinstance(self.allow_stairs, bool), "SiteConfig", "allow_stairs", self.allow_stairs,
                "must be true or false")


# ------------------------------------------------------------------------------ spec
@dataclass(frozen=True)
class DoorPose:
    """Where a robot stands at a lift door or a stair end: a ``base_link`` pose in ``map``."""

    level: str
    x: float
    y: float
    yaw: float = 0.0

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y], dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        return {"x": self.x, "y": self.y, "yaw": self.yaw}


@dataclass(frozen=True)
class SiteLevel:
    name: str
    elevation: float = 0.0
    """Height (m) of the floor above the site's origin."""
    bundle: str | None = None
    """Map bundle directory of the level (relative paths resolve against the site file)."""
    capture: str | None = None
    """Capture directory of the level (what ``lamp build`` builds; relative to the site file)."""


@dataclass(frozen=True)
class Lift:
    id: str
    levels: tuple[str, ...]
    doors: dict[str, DoorPose]
    time_s: float = 30.0
    """Seconds of one ride (waiting, doors, acceleration)."""
    travel_s_per_m: float = 1.0
    """Further seconds per metre of elevation change."""

    def ride_s(self, dz: float) -> float:
        return self.time_s + self.travel_s_per_m * abs(dz)


@dataclass(frozen=True)
class Stair:
    id: str
    ends: tuple[DoorPose, DoorPose]
    length_m: float
    type: str = "stairs"
    """``stairs`` (used only when a query allows stairs) or ``ramp``."""
    robot_usable: bool = True
    """False: no robot uses it, whatever the query allows."""


@dataclass(frozen=True)
class SiteSpec:
    """A parsed, validated site file."""

    site: str
    levels: dict[str, SiteLevel]
    lifts: tuple[Lift, ...] = ()
    stairs: tuple[Stair, ...] = ()
    robot_speed_mps: float = 1.0
    source: str = "<site>"
    """The file (or label) the spec came from; errors name it."""
    root: Path | None = None
    """Directory relative bundle paths resolve against."""

    def level_names_by_elevation(self) -> list[str]:
        return sorted(self.levels, key=lambda n: (self.levels[n].elevation, n))

    def bundle_path(self, level: str, key: str = "bundle") -> Path | None:
        """The level's bundle (or ``key="capture"``: capture) directory, resolved."""
        b = getattr(self.levels[level], key)
        if b is None:
            return None
        p = Path(b)
        return p if p.is_absolute() or self.root is None else self.root / p

    def transitions(self) -> list[dict[str, Any]]:
        """The declared transitions as plain dicts (what ``GET /v1/sites/{id}`` lists)."""
        out: list[dict[str, Any]] = []
        for lift in self.lifts:
            out.append({"type": "lift", "id": lift.id, "levels": list(lift.levels),
                        "doors": {lv: d.to_dict() for lv, d in lift.doors.items()},
                        "time_s": lift.time_s, "travel_s_per_m": lift.travel_s_per_m})
        for s in self.stairs:
            out.append({"type": s.type, "id": s.id, "levels": [s.ends[0].level, s.ends[1].level],
                        "ends": [{"level": e.level, **e.to_dict()} for e in s.ends],
                        "length_m": s.length_m, "robot_usable": s.robot_usable})
        return out

    def to_dict(self, *, with_bundles: bool = True) -> dict[str, Any]:
        """The site file's document (``parse_site(spec.to_dict())`` gives the spec back)."""
        levels = {}
        for n in self.level_names_by_elevation():
            lv = self.levels[n]
            levels[n] = {"elevation": lv.elevation, **({"bundle": lv.bundle} if with_bundles and lv.bundle else {}),
                         **({"capture": lv.capture} if with_bundles and lv.capture else {})}
        return {
            "format": SITE_FORMAT, "site": self.site, "robot_speed_mps": self.robot_speed_mps, "levels": levels,
            "lifts": [{"id": lf.id, "levels": list(lf.levels), "doors": {k: d.to_dict() for k, d in lf.doors.items()},
                       "time_s": lf.time_s, "travel_s_per_m": lf.travel_s_per_m} for lf in self.lifts],
            "stairs": [{"id": s.id, "type": s.type, "ends": [{"level": e.level, **e.to_dict()} for e in s.ends],
                        "length_m": s.length_m, "robot_usable": s.robot_usable} for s in self.stairs],
        }


class _Reader:
    """Typed field access that raises :class:`SiteError` naming file, entry and field."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, msg: str, entry: str | None = None, field: str | None = None) -> SiteError:
        return SiteError(msg, file=self.source, entry=entry, field=field)

    def obj(self, v: Any, entry: str | None, field: str | None) -> dict:
        if not isinstance(v, dict):
            raise self.fail(f"must be a mapping, got {type(v).__name__}", entry, field)
        return v

    def known(self, d: dict, allowed: set[str], entry: str | None, prefix: str = "") -> None:
        extra = sorted(set(d) - allowed)
        if extra:
            raise self.fail(f"unknown field; allowed: {', '.join(sorted(allowed))}", entry, prefix + str(extra[0]))

    def num(self, d: dict, key: str, entry: str | None, *, default: Any = ..., lo: float | None = None,
            positive: bool = False, prefix: str = "") -> float:
        if key not in d:
            if default is ...:
                raise self.fail("missing", entry, prefix + key)
            return default
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(f"must be a finite number, got {v!r}", entry, prefix + key)
        if positive and v <= 0:
            raise self.fail(f"must be > 0, got {v!r}", entry, prefix + key)
        if lo is not None and v < lo:
            raise self.fail(f"must be >= {lo}, got {v!r}", entry, prefix + key)
        return float(v)

    def name(self, v: Any, entry: str | None, field: str) -> str:
        if not isinstance(v, str) or not v.strip():
            raise self.fail(f"must be a non-empty string, got {v!r}", entry, field)
        return v

    def level(self, v: Any, levels: dict, entry: str, field: str) -> str:
        name = self.name(v, entry, field)
        if name not in levels:
            raise self.fail(f"unknown level {name!r}; the site's levels are {', '.join(levels)}", entry, field)
        return name

    def pose(self, d: Any, level: str, entry: str, prefix: str) -> DoorPose:
        d = self.obj(d, entry, prefix.rstrip("."))
        self.known(d, {"x", "y", "yaw", "level"}, entry, prefix)
        return DoorPose(level=level, x=self.num(d, "x", entry, prefix=prefix), y=self.num(d, "y", entry, prefix=prefix),
                        yaw=self.num(d, "yaw", entry, default=0.0, prefix=prefix))


def parse_site(doc: Any, source: str = "<site>", root: str | os.PathLike | None = None) -> SiteSpec:
    """Validate a site document (the parsed YAML/JSON) into a :class:`SiteSpec`."""
    r = _Reader(source)
    doc = r.obj(doc, None, None)
    r.known(doc, {"format", "site", "robot_speed_mps", "levels", "lifts", "stairs"}, None)
    fmt = doc.get("format", SITE_FORMAT)
    if fmt != SITE_FORMAT:
        raise r.fail(f"is {fmt!r}, expected {SITE_FORMAT!r}", None, "format")
    site = r.name(doc.get("site"), None, "site")
    speed = r.num(doc, "robot_speed_mps", None, default=1.0, positive=True)
    lv_doc = r.obj(doc.get("levels"), None, "levels")
    if not lv_doc:
        raise r.fail("a site needs at least one level", None, "levels")
    levels: dict[str, SiteLevel] = {}
    for name, d in lv_doc.items():
        entry = f"levels.{name}"
        r.name(name, None, "levels")
        d = r.obj({} if d is None else d, entry, None)
        r.known(d, {"elevation", "bundle", "capture"}, entry)
        for key in ("bundle", "capture"):
            b = d.get(key)
            if b is not None and (not isinstance(b, str) or not b):
                raise r.fail(f"must be a path string, got {b!r}", entry, key)
        levels[str(name)] = SiteLevel(str(name), r.num(d, "elevation", entry, default=0.0), d.get("bundle"),
                                      d.get("capture"))
    seen: dict[str, str] = {}

    def check_id(v: Any, entry: str) -> str:
        i = r.name(v, entry, "id")
        if i in seen:
            raise r.fail(f"duplicate id {i!r} (also {seen[i]}); lift and stair ids are unique in a site",
                         entry, "id")
        seen[i] = entry
        return i

    def entries(key: str, what: str, allowed: set[str]):
        """``(id, entry name, mapping)`` of every item of the list ``doc[key]``."""
        items = doc.get(key) or []
        if not isinstance(items, list):
            raise r.fail(f"must be a list of {what}", None, key)
        for k, d in enumerate(items):
            d = r.obj(d, f"{key}[{k}]", None)
            i = check_id(d.get("id"), f"{key}[{k}]")
            r.known(d, allowed, f"{key}[{k}] '{i}'")
            yield i, f"{key}[{k}] '{i}'", d

    lifts = []
    for lid, entry, d in entries("lifts", "lifts", {"id", "levels", "doors", "time_s", "travel_s_per_m"}):
        served = d.get("levels")
        if not isinstance(served, list) or len(served) < 2:
            raise r.fail("must list at least two levels served", entry, "levels")
        served_t = tuple(r.level(v, levels, entry, f"levels[{j}]") for j, v in enumerate(served))
        if len(set(served_t)) != len(served_t):
            raise r.fail("lists a level twice", entry, "levels")
        doors_d = r.obj(d.get("doors"), entry, "doors")
        doors = {}
        for lv, pd in doors_d.items():
            lvn = r.level(lv, levels, entry, f"doors.{lv}")
            if lvn not in served_t:
                raise r.fail(f"the lift does not serve level {lvn!r} (levels: {', '.join(served_t)})", entry,
                             f"doors.{lv}")
            doors[lvn] = r.pose(pd, lvn, entry, f"doors.{lv}.")
        missing = [lv for lv in served_t if lv not in doors]
        if missing:
            raise r.fail(f"no door given on served level {missing[0]!r}", entry, f"doors.{missing[0]}")
        lifts.append(Lift(lid, served_t, doors, r.num(d, "time_s", entry, default=30.0, lo=0.0),
                          r.num(d, "travel_s_per_m", entry, default=1.0, lo=0.0)))
    stairs = []
    for sid, entry, d in entries("stairs", "stairs and ramps", {"id", "type", "ends", "length_m", "robot_usable"}):
        typ = d.get("type", "stairs")
        if typ not in ("stairs", "ramp"):
            raise r.fail(f"must be 'stairs' or 'ramp', got {typ!r}", entry, "type")
        ends_d = d.get("ends")
        if not isinstance(ends_d, list) or len(ends_d) != 2:
            raise r.fail("must be a list of exactly two ends", entry, "ends")
        ends = []
        for j, e in enumerate(ends_d):
            e = r.obj(e, entry, f"ends[{j}]")
            lv = r.level(e.get("level"), levels, entry, f"ends[{j}].level")
            ends.append(r.pose(e, lv, entry, f"ends[{j}]."))
        if ends[0].level == ends[1].level:
            raise r.fail(f"both ends are on level {ends[0].level!r}", entry, "ends[1].level")
        usable = d.get("robot_usable", True)
        if not isinstance(usable, bool):
            raise r.fail(f"must be true or false, got {usable!r}", entry, "robot_usable")
        stairs.append(Stair(sid, (ends[0], ends[1]), r.num(d, "length_m", entry, positive=True), typ, usable))
    return SiteSpec(site=site, levels=levels, lifts=tuple(lifts), stairs=tuple(stairs), robot_speed_mps=speed,
                    source=source, root=Path(root) if root is not None else None)


def _yaml_loader():
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        pass

    def construct_mapping(loader, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return loader.construct_mapping(node, deep)

    UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, construct_mapping)
    return UniqueKeyLoader


def find_site_file(path: str | os.PathLike) -> Path | None:
    """``path`` itself when it is a site file, the site file inside it when a directory, else None."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() in (".yaml", ".yml", ".json"):
        return p
    if p.is_dir():
        for n in SITE_FILE_NAMES:
            if (p / n).is_file():
                return p / n
    return None


def read_site_text(text: str, source: str, root: str | os.PathLike | None = None) -> SiteSpec:
    """Parse a site document from text (JSON or YAML; duplicate keys refused in both)."""
    import yaml

    stripped = text.lstrip()
    try:
        if stripped.startswith("{") or source.lower().endswith(".json"):
            def no_dupes(pairs):
                keys = [k for k, _ in pairs]
                dup = next((k for k in keys if keys.count(k) > 1), None)
                if dup is not None:
                    raise ValueError(f"duplicate key {dup!r}")
                return dict(pairs)

            doc = json.loads(text, object_pairs_hook=no_dupes)
        else:
            doc = yaml.load(text, Loader=_yaml_loader())  # noqa: S506 - a SafeLoader subclass
    except (ValueError, yaml.YAMLError) as e:
        raise SiteError(f"not valid JSON/YAML: {e}", file=source) from None
    return parse_site(doc, source, root)


def load_site_file(path: str | os.PathLike) -> SiteSpec:
    """Read and validate a site file (or the ``site.yaml`` of a directory)."""
    p = find_site_file(path)
    if p is None:
        raise SiteError(f"no site file (one of {', '.join(SITE_FILE_NAMES)}, or a .yaml/.json file)", file=str(path))
    try:
        text = p.read_text()
    except OSError as e:
        raise SiteError(f"cannot read: {e}", file=str(p)) from None
    return read_site_text(text, str(p), p.parent)


def write_site_file(spec: SiteSpec, path: str | os.PathLike) -> Path:
    """Write ``spec`` as YAML (``.yaml``/``.yml``) or JSON, atomically."""
    import yaml

    p = Path(path)
    doc = spec.to_dict()
    text = json.dumps(doc, indent=2) if p.suffix.lower() == ".json" else yaml.safe_dump(doc, sort_keys=False)
    return atomic_write_text(p, text)


# ------------------------------------------------------------------------------ joined graph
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
            a, b = (self._add_portal(s.type, s.id, e, f"stairs[{k}] '{s.id}'", f"ends[{j}]")
                    for j, e in enumerate(s.ends))
            if s.robot_usable:
                self.transition_edges.append((a, b, s.length_m, s.type, s.id))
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


# ------------------------------------------------------------------------------ site query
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
    immutable results)."""

    def __init__(self, spec: SiteSpec, maps: dict[str, Any], config: SiteConfig | None = None):
        self.spec, self.config = spec, config or SiteConfig()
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
        self.encoder_id, self.dim = next(iter(encs)) if encs else ("", 0)
        self.joined = JoinedGraph(spec, {lv: m.graph for lv, m in maps.items()}, self.config)
        self._door_poses: dict[tuple, np.ndarray] = {}

    @property
    def site_id(self) -> str:
        return self.spec.site

    def elevation(self, level: str) -> float:
        return self.spec.levels[level].elevation

    def check_level(self, level: str | None) -> str:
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
            from .geometry import camera_quat_from_yaw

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
        scores = self.level_scores(z)
        goal_lv = max(self.levels, key=lambda lv: (scores[lv], lv == lv0))
        t1 = time.perf_counter()
        if goal_lv == lv0:
            res = plan(m0, z, start, **options)
            leg = Leg(lv0, list(res.coarse_nodes), np.asarray(res.coarse_waypoints), float(res.coarse_length_m), res)
            t2 = time.perf_counter()
            return SiteQueryResult(goal_lv, lv0, res, [leg], [], scores, float(res.length_m),
                                   {"levels": (t1 - t0) * 1e3, "route": (t2 - t1) * 1e3, **res.timing_ms})
        J = self.joined
        # The start lies on the driven graph of its level, on a node or mid-edge: leave by the edge end
        # from which the goal level is reached more cheaply.
        sp = m0.planner.locate(start[:3])
        ends = [(sp.node, 0.0)] if sp.node >= 0 or sp.edge < 0 else \
            [(int(m0.graph.edges[sp.edge][0]), sp.arc), (int(m0.graph.edges[sp.edge][1]),
                                                         float(m0.planner.locator.lengths[sp.edge]) - sp.arc)]
        tried = []
        for end, along in ends:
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
        entry = np.asarray(start[None, :3], dtype=np.float64)
        if sp.edge >= 0 and sp.node < 0:  # along the start's edge to the end it leaves by
            u = int(m0.graph.edges[sp.edge][0])
            entry = np.concatenate([entry, m0.planner.locator.piece(
                m0.graph.polylines[sp.edge], sp.edge, sp.arc,
                0.0 if end == u else float(m0.planner.locator.lengths[sp.edge]))], 0)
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
    from .bundle import load_bundle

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


# ------------------------------------------------------------------------------ the answer
SITE_OPTIONS = ("allow_stairs",)
"""Query options the site handles itself (the rest go to the contract and the planner)."""


def _leg_dict(site: Site, leg: Leg, final_yaw: float, stamp=None, spacing_m: float | None = None,
              detail: str = "lean", tolerance_m: float | None = None) -> dict[str, Any]:
    """A leg that does not hold the goal, shaped as the contract's legs are (``fine_path`` None)."""
    from .query import DEFAULT_NAV_PATH_SPACING_M, DEFAULT_PATH_TOLERANCE_M, level_paths

    lv, elev = leg.level, site.elevation(leg.level)
    paths = level_paths(lv, elev, site.maps[lv].graph.poses, leg.nodes, leg.waypoints, None, final_yaw, None,
                        coarse_length_m=leg.length_m, fine_length_m=None, detail=detail,
                        tolerance_m=tolerance_m or DEFAULT_PATH_TOLERANCE_M,
                        spacing_m=spacing_m or DEFAULT_NAV_PATH_SPACING_M, stamp=stamp)
    return {"level_name": lv, "elevation_m": elev, **paths, "length_m": float(leg.length_m)}


def site_answer(site: Site, sres: SiteQueryResult, start, *, goal_start=None, site_version: int | None = None,
                map_versions: dict[str, int] | None = None, timing_ms: dict[str, float] | None = None,
                nav_path_spacing_m: float | None = None, start_distance_m: float | None = None,
                return_node_scores: bool = False, detail: str = "lean",
                path_tolerance_m: float | None = None) -> dict[str, Any]:
    """The answer of a site query: the contract's answer on the goal level (``lamp_core.query.answer``);
    on a route over several levels, one leg per level driven, in order, and the transitions between
    them.

    On a route over several levels the route lives in ``legs`` only: the top-level ``coarse_path``,
    ``fine_path`` and ``nav_path`` are null (never a copy of a leg); a robot follows ``legs`` in order,
    riding each ``transitions[i]`` between ``legs[i]`` and ``legs[i + 1]``.
    """
    from .query import (ANGLE_DECIMALS, DEFAULT_NAV_PATH_SPACING_M, DEFAULT_PATH_TOLERANCE_M, answer, base_pose,
                        ros_time)

    glv = sres.goal_level
    gmap = site.maps[glv]
    spacing = nav_path_spacing_m or DEFAULT_NAV_PATH_SPACING_M
    tol = path_tolerance_m or DEFAULT_PATH_TOLERANCE_M
    stamp = ros_time(time.time())
    out = answer(sres.result, gmap, goal_start if goal_start is not None else start, site_id=site.site_id,
                 level_name=glv, map_version=(map_versions or {}).get(glv), timing_ms=timing_ms,
                 nav_path_spacing_m=spacing, start_distance_m=start_distance_m if len(sres.legs) == 1 else None,
                 return_node_scores=return_node_scores, stamp=stamp, detail=detail, path_tolerance_m=tol)
    out["transitions"] = [t.to_dict() for t in sres.transitions]
    lv0 = sres.start_level
    if len(sres.legs) > 1:
        last = {"level_name": glv, "elevation_m": float(gmap.elevation),
                **{k: out.pop(k) for k in ("coarse_path", "fine_path", "nav_path")},
                "length_m": float(sres.legs[-1].length_m) + float(sres.result.fine_length_m)}  # from the arrival door
        out.update(coarse_path=None, fine_path=None, nav_path=None)
        out["legs"] = [_leg_dict(site, leg, float(sres.transitions[k].from_pose.yaw), stamp, spacing, detail, tol)
                       for k, leg in enumerate(sres.legs[:-1])] + [last]
        e0 = site.elevation(lv0)
        s0 = sres.legs[0].nodes[0] if sres.legs[0].nodes else site.maps[lv0].planner.nearest_node(start.pose[:3])
        out["start"] = {"level_name": lv0, "pose": base_pose(start.pose[:3], start.yaw, e0),
                        "yaw": round(float(start.yaw), ANGLE_DECIMALS),
                        "node_id": int(s0), "distance_to_graph_m": start_distance_m}
        out["scores"]["start_node_distance_m"] = float(np.linalg.norm(
            site.maps[lv0].graph.poses[s0, :3] - start.pose[:3]))
        out["scores"]["path_length_m"] = float(sum(lg["length_m"] for lg in out["legs"]))
    out["level_scores"] = {k: float(v) for k, v in sres.level_scores.items()}
    out["scores"]["route_cost_m"] = float(sres.route_cost_m)
    out["site_version"] = site_version
    return out


def run_site_query(site: Site, request, *, site_version: int | None = None,
                   map_versions: dict[str, int] | None = None, device: str = "cpu", embed_text=None,
                   max_text_length: int | None = None, max_start_distance_m: float | None = None,
                   plan=None) -> dict[str, Any]:
    """Answer ``request`` (the body of ``POST /v1/query``) on a whole site: the one entry of the CLI
    and the service for sites of several levels (a one-level site gives ``run_query``'s answer
    with ``transitions: []``). ``start.level_name`` is required when the site has several levels.

    ``plan(lamp_map, z, start_pose, **planner_options)`` is the goal level's search (the
    service's batching hook); default ``LampMap.query``.
    """
    from .errors import ConfigError
    from .query import (ANSWER_OPTIONS, DEFAULT_MAX_START_DISTANCE_M, DEFAULT_MAX_TEXT_LENGTH, StartPose, _option,
                        answer_options, check_bool_option, check_start_on_map, parse_start, resolve_goal)

    t0 = time.perf_counter()
    opts = dict(request.get("options") or {})
    start = parse_start(request.get("start"))
    lv0 = site.check_level(start.level_name)
    m0 = site.maps[lv0]
    shape = answer_options(opts)
    limit = _option(opts, "max_start_distance_m", max_start_distance_m or DEFAULT_MAX_START_DISTANCE_M,
                    "/options/max_start_distance_m")
    dist = check_start_on_map(m0, start, limit)
    goal = resolve_goal(request.get("goal"), m0, device=device, embed_text=embed_text,
                        max_text_length=max_text_length or DEFAULT_MAX_TEXT_LENGTH)
    allow = check_bool_option(opts, "allow_stairs")
    planner_options = {k: v for k, v in opts.items()
                       if k not in ANSWER_OPTIONS and k not in SITE_OPTIONS and v is not None}
    try:
        sres = site.query(goal.z, start.pose, lv0, allow_stairs=allow, plan=plan, **planner_options)
    except ConfigError as e:
        field_ = getattr(e, "pointer", None)
        raise QueryError(str(e), code="BAD_OPTIONS", pointer=f"/options/{field_}" if field_ else "/options") from None
    # "coarse" includes scoring the goal on every level and the joined-graph route.
    timing = {"text_embed": goal.embed_ms if goal.kind == "text" else 0.0,
              "coarse": float(sres.timing_ms.get("levels", 0.0) + sres.timing_ms.get("coarse", 0.0)),
              "fine": float(sres.timing_ms.get("fine", 0.0)),
              "total": (time.perf_counter() - t0) * 1e3}
    goal_start = None
    if len(sres.legs) > 1:
        t = sres.transitions[-1].to_pose
        goal_start = StartPose(pose=site.door_start_pose(sres.goal_level, t), yaw=float(t.yaw),
                               level_name=sres.goal_level)
    return site_answer(site, sres, start, goal_start=goal_start, site_version=site_version, map_versions=map_versions,
                       timing_ms=timing, start_distance_m=dist, **shape)


def build_site(source: str | os.PathLike, out_dir: str | os.PathLike, *, preset: str | None = None,
               progress: bool = False, device: str = "cpu", **build_kwargs) -> tuple[Path, dict[str, Any]]:
    """Build every level's capture of a site file (``levels.<name>.capture``, default the
    directory ``<name>`` beside the file) into ``out_dir/<level>`` and write
    ``out_dir/site.yaml`` naming the bundles. Returns ``(site file, {level: build report})``."""
    from dataclasses import replace as dc_replace

    from .build import BuildConfig, build_map
    from .capture import read_capture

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
    from .graph import TopoGraph

    JoinedGraph(built, {lv: TopoGraph.load(out / lv / "graph.npz") for lv in levels})  # doors on the maps
    return write_site_file(built, out / "site.yaml"), reports
