"""The site file (``lamp-site/1``): its parsing, checks and files (see :mod:`lamp_core.site`)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import require, require_positive
from ..errors import LampError
from ..fsio import atomic_write_text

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
