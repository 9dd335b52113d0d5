"""Map store: importing, replacing and deleting level maps (files + database + registry).

Imported bundles are copied into managed storage ``<data_dir>/maps/<site>/<level>/v<version>``
(only the files named in ``bundle.json``, never links), verified there (sha256 of every
file), loaded, written to the database (level row, nodes, edges) and then swapped into the
registry. The previous version's directory is kept until the next replacement, so a query
in flight never loses its files.

Uploads (tar / tar.gz / zip) are extracted by hand: only regular files and directories,
no absolute paths, no ``..``, no links, bounded count and size.
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import shutil
import stat
import tarfile
import threading
import zipfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path, PurePosixPath
from typing import BinaryIO

import numpy as np
from sqlalchemy import delete, func, insert, select
from sqlalchemy.orm import Session, sessionmaker

from lamp_core.errors import BundleError
from lamp_core.fsio import find_leftovers, remove_dir, remove_leftovers, replace_dir, scratch_dir, staging_dir

from .db import insert_ignore, session_scope
from .errors import ApiError, is_disk_full
from .models import Edge, Level, Node, Site
from .registry import LoadedMap, MapRegistry, load_map
from .settings import Settings

log = logging.getLogger("lamp.store")

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
"""Site ids and level names (they become directory names)."""
MAX_ARCHIVE_MEMBERS = 1000
UPLOAD_PREFIX = "upload-"


@dataclass(frozen=True)
class ImportResult:
    site_id: str
    level: Level
    created: bool
    """True when the (site, level) was new; False when an existing map was replaced."""


def _now() -> datetime:
    return datetime.now(timezone.utc)


def check_name(value: str, what: str) -> str:
    if not isinstance(value, str) or not NAME_RE.match(value):
        raise ApiError("BAD_BUNDLE", f"{what} {value!r} is not allowed: use 1-128 characters "
                                     f"A-Z a-z 0-9 . _ - starting with a letter or digit")
    return value


class MapStore:
    def __init__(self, settings: Settings, sessions: sessionmaker[Session], registry: MapRegistry,
                 metrics=None) -> None:
        self.settings = settings
        self.sessions = sessions
        self.registry = registry
        self.metrics = metrics
        self._write_lock = threading.Lock()
        self.data_dir = settings.resolved_data_dir
        self.maps_dir = settings.maps_dir
        self.tmp_dir = self.data_dir / "tmp"
        self._counted: dict[str, int] = {}
        """Registry counters already added to the metrics (``_update_gauge``)."""

    # ------------------------------------------------------------------ start-up
    def has_any_level(self) -> bool:
        with self.sessions() as s:
            return (s.scalar(select(func.count()).select_from(Level)) or 0) > 0

    def load_all(self) -> tuple[int, list[str]]:
        """Load every level of the database into the registry; returns (loaded, failures). Under a
        memory budget (``LAMP_MAP_MEMORY_MB``) levels are loaded until the budget is full and the
        rest are registered unloaded: each loads on its first use (``app.registry``)."""
        with self.sessions() as s:
            rows = s.scalars(select(Level).join(Level.site).order_by(Site.site_id, Level.level_name)).all()
            rows = [(lv.site.site_id, lv) for lv in rows]
            s.expunge_all()
        ok, failed = 0, []
        budget = self.registry.budget_bytes
        for site_id, level in rows:
            if budget is not None and self.registry.resident_total() >= budget:
                self.registry.register_evicted(site_id, level.level_name, level.version, level.sha256,
                                               Path(level.bundle_path), summary=level_row_summary(level))
                continue
            try:
                ok += self.load_level(site_id, level.level_name) is not None
            except Exception as e:  # noqa: BLE001 - one broken bundle must not stop the others
                failed.append(f"{site_id}/{level.level_name}: {e}")
        self._update_gauge()
        return ok, failed

    def load_level(self, site_id: str, level_name: str) -> LoadedMap | None:
        """Serve the database's current version of a level: from this replica's verified copy,
        else written out from the database's blobs (hashes checked, ``app.sharing``). Returns
        the served entry (None when the level is gone); a failure is recorded (queries get
        MAP_UNAVAILABLE unless an older version is still served) and raised."""
        from .sharing import materialize

        try:
            with self.sessions() as s:
                got = materialize(s, site_id, level_name, self.maps_dir)
            if got is None:
                return None
            rec, path = got
            lamp_map = load_map(path, self.settings.device, heatmap_grid=self.registry.budget_bytes is None)
        except Exception as e:
            log.error("cannot load %s/%s: %s", site_id, level_name, e)
            self.registry.mark_failed(site_id, level_name, f"{type(e).__name__}: {e}")
            raise
        entry = LoadedMap(site_id, level_name, rec.version, rec.sha256, path, lamp_map)
        self.registry.install(entry)
        if path.parent == self.maps_dir / site_id / level_name:
            self._prune_versions(path.parent, keep={rec.version, rec.version - 1})
        self._update_gauge()
        return self.registry.peek(site_id, level_name)

    def _update_gauge(self) -> None:
        if self.metrics is not None:
            m = self.metrics
            m.maps_loaded.set(len(self.registry))
            mem = self.registry.memory()
            m.map_memory_budget.set(mem["budget_bytes"] or 0)
            for r in mem["resident"]:
                m.map_resident_bytes.labels(site_id=r["site_id"], level_name=r["level_name"]).set(r["bytes"])
            for r in mem["evicted"]:
                m.map_resident_bytes.labels(site_id=r["site_id"], level_name=r["level_name"]).set(0)
            for counter, key in ((m.map_evictions, "evictions"), (m.map_loads_on_use, "loads")):
                done = self._counted.get(key, 0)
                if mem[key] > done:
                    counter.inc(mem[key] - done)
                    self._counted[key] = mem[key]

    # ------------------------------------------------------------------ sources
    def resolve_server_path(self, raw: str) -> Path:
        """A bundle directory named by a client: must exist and lie inside the data dir."""
        if "\x00" in raw:
            raise ApiError("PATH_NOT_ALLOWED", "path contains a NUL byte", errors=[{"pointer": "/path",
                                                                                   "detail": "NUL byte"}])
        p = Path(raw)  # never expanded: '~' is the server user's home, and '~name' can raise
        if not p.is_absolute():
            p = self.data_dir / p
        try:
            real = p.resolve(strict=True)
        except (FileNotFoundError, RuntimeError, OSError):
            raise ApiError("PATH_NOT_ALLOWED", f"{raw!r} does not exist on the server",
                           errors=[{"pointer": "/path", "detail": "no such directory"}]) from None
        if not real.is_relative_to(self.data_dir):
            raise ApiError("PATH_NOT_ALLOWED",
                           f"{raw!r} is outside the data directory; server-side imports must lie inside "
                           f"LAMP_DATA_DIR ({self.data_dir})",
                           errors=[{"pointer": "/path", "detail": "outside LAMP_DATA_DIR"}])
        if not real.is_dir():
            raise ApiError("PATH_NOT_ALLOWED", f"{raw!r} is not a directory",
                           errors=[{"pointer": "/path", "detail": "not a directory"}])
        return real

    def extract_archive(self, fileobj: BinaryIO, dest: Path, marker: str = "bundle.json") -> Path:
        """Safely extract a tar/tar.gz/zip upload into ``dest``; returns the bundle directory in it
        (``marker``: the file that names the directory, ``capture.json`` for a capture)."""
        head = fileobj.read(512)
        fileobj.seek(0)
        limit = self.settings.max_upload_bytes
        if head[:4] == b"PK\x03\x04":
            _extract_zip(fileobj, dest, limit)
        elif head[:2] == b"\x1f\x8b" or head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00" \
                or head[257:262] == b"ustar":
            _extract_tar(fileobj, dest, limit)
        else:
            raise ApiError("BAD_ARCHIVE", "upload is neither a tar (optionally gzip/bz2/xz) nor a zip archive")
        roots = sorted({p.parent for p in dest.rglob(marker)})
        if len(roots) != 1:
            what = "bundle" if marker == "bundle.json" else "capture"
            raise ApiError("BAD_ARCHIVE", f"the archive must hold exactly one {what} (a directory with "
                                          f"{marker}); found {len(roots)}")
        return roots[0]

    def upload_dir(self):
        """Context manager: a locked scratch directory ``<data_dir>/tmp/upload-*`` for one upload,
        removed at the end (and by :meth:`recover` after a crash)."""
        return scratch_dir(self.tmp_dir, UPLOAD_PREFIX)

    def recover(self) -> list:
        """Start-up: remove what crashed processes left in the data dir (upload scratch dirs,
        staging and swapped-out directories of map copies and builds). Only leftovers that no
        live process holds are removed; each is logged and counted in ``/metrics``."""
        found = find_leftovers(self.data_dir, scratch=[(self.tmp_dir, UPLOAD_PREFIX)])
        removed = remove_leftovers(found)
        for item in removed:
            kind = "upload" if item.path.parent == self.tmp_dir else "staging"
            log.warning("removed a leftover of an earlier crash: %s (%d bytes)", item.path, item.bytes)
            if self.metrics is not None:
                self.metrics.leftovers_removed.labels(kind=kind).inc()
                self.metrics.leftover_bytes_removed.inc(item.bytes)
        if removed:
            log.warning("crash recovery: removed %d leftover(s), %.1f MiB", len(removed),
                        sum(i.bytes for i in removed) / 2**20)
        return removed

    # ------------------------------------------------------------------ writes
    def import_bundle(self, src: Path, *, mode: str, site_id: str | None = None,
                      level_name: str | None = None) -> ImportResult:
        """Import the bundle at ``src``.

        ``mode``: ``"create"`` (409 if the level exists), ``"replace"`` (create or replace; the
        bundle's site and level must equal ``site_id`` / ``level_name``).
        """
        try:
            return self._import(src, mode=mode, site_id=site_id, level_name=level_name)
        except BaseException:
            if self.metrics is not None:
                self.metrics.imports_total.labels(outcome="error").inc()
            raise

    def _import(self, src: Path, *, mode: str, site_id: str | None, level_name: str | None) -> ImportResult:
        from lamp_core.bundle import read_meta, verify_bundle

        meta = read_meta(src)
        b_site = check_name(str(meta["site"]), "site id")
        b_level = check_name(str(meta["level"]), "level name")
        if mode == "replace" and (b_site, b_level) != (site_id, level_name):
            raise ApiError("BAD_BUNDLE", f"the bundle is for {b_site}/{b_level}, not {site_id}/{level_name}")
        if meta.get("random_weights") and not self.settings.allow_random_weights:
            raise ApiError("RANDOM_WEIGHTS_REFUSED",
                           f"bundle {b_site}/{b_level} was built with random (test-only) encoder weights; "
                           f"set LAMP_ALLOW_RANDOM_WEIGHTS=1 to import it anyway")
        from .sharing import claim_version, drop_unused_blobs, name_files, set_head, write_blobs

        dest = None
        # One transaction from the version claim to the head update: the map is in the database
        # whole or not at all, and imports of one level (from any replica) run one at a time.
        with self._write_lock:
            try:
                with session_scope(self.sessions) as s:
                    last = claim_version(s, b_site, b_level)
                    existing = s.scalar(select(Level).join(Level.site)
                                        .where(Site.site_id == b_site, Level.level_name == b_level))
                    if existing is not None and mode == "create":
                        raise ApiError("MAP_EXISTS", f"{b_site}/{b_level} already has a map (version "
                                                     f"{existing.version}); replace it with "
                                                     f"PUT /v1/admin/maps/{b_site}/{b_level}")
                    created = existing is None
                    version = max(last, existing.version if existing is not None else 0) + 1
                    dest = self.maps_dir / b_site / b_level / f"v{version}"
                    _copy_bundle(src, meta, dest)
                    meta = verify_bundle(dest)
                    digests = write_blobs(s, dest, meta)
                    try:
                        lamp_map = load_map(dest, self.settings.device, heatmap_grid=self.registry.budget_bytes is None)
                    except BundleError:
                        raise
                    except Exception as e:  # noqa: BLE001 - a bundle that does not load is a bad bundle
                        raise BundleError(f"{b_site}/{b_level}: the bundle does not load: {e}") from e
                    digest = _bundle_sha256(meta)
                    level = self._write_rows(s, b_site, b_level, version, dest, digest, meta, lamp_map)
                    name_files(s, level.id, digests)
                    set_head(s, b_site, b_level, version, digest)
                    drop_unused_blobs(s)
            except BaseException:
                if dest is not None:
                    remove_dir(dest)
                raise
            self.registry.install(LoadedMap(b_site, b_level, version, digest, dest, lamp_map))
            self._update_gauge()
            self._prune_versions(dest.parent, keep={version, version - 1})
        if self.metrics is not None:
            self.metrics.imports_total.labels(outcome="created" if created else "replaced").inc()
        log.info("imported %s/%s version %d (%d nodes) from %s", b_site, b_level, version,
                 level.node_count, src)
        return ImportResult(site_id=b_site, level=level, created=created)

    def _write_rows(self, s: Session, site_id: str, level_name: str, version: int, path: Path, digest: str,
                    meta: dict, lamp_map) -> Level:
        from lamp_core.geometry import yaw_from_camera_quat

        g = lamp_map.graph
        poses = np.asarray(g.poses, dtype=np.float64)  # [K, 7]
        yaws = yaw_from_camera_quat(poses[:, 3:]) if len(poses) else np.zeros(0)
        scores = {k: np.asarray(v, dtype=np.float64) for k, v in (g.scores or {}).items()
                  if np.ndim(v) == 1 and len(v) == len(poses)}
        lo, hi = lamp_map.bounds()
        edges = np.asarray(g.edges, dtype=np.int64).reshape(-1, 2)
        lengths = np.asarray(g.lengths, dtype=np.float64).reshape(-1)
        now = _now()
        insert_ignore(s, Site, [{"site_id": site_id, "created_at": now}])  # another replica may add it too
        site = s.scalar(select(Site).where(Site.site_id == site_id))
        level = s.scalar(select(Level).where(Level.site_pk == site.id, Level.level_name == level_name))
        if level is None:
            level = Level(site_pk=site.id, level_name=level_name, created_at=now)
            s.add(level)
        level.elevation = float(lamp_map.elevation)
        level.bundle_path = str(path)
        level.sha256 = digest
        level.encoder_id = str(lamp_map.encoder_id)
        level.dimension = int(lamp_map.dim)
        level.version = version
        level.map_id = str(meta.get("map_id", ""))[:64]
        level.updated_at = now
        level.simulated = bool(lamp_map.simulated)
        level.node_count = int(len(poses))
        level.edge_count = int(len(edges))
        level.bounds = {"min": [float(v) for v in lo], "max": [float(v) for v in hi]}
        s.flush()
        s.execute(delete(Node).where(Node.level_pk == level.id))
        s.execute(delete(Edge).where(Edge.level_pk == level.id))
        if len(poses):
            s.execute(insert(Node), [
                {"level_pk": level.id, "node_index": i, "tx": p[0], "ty": p[1], "tz": p[2], "qx": p[3],
                 "qy": p[4], "qz": p[5], "qw": p[6], "yaw": float(yaws[i]),
                 "scores": {k: float(v[i]) for k, v in scores.items()}}
                for i, p in enumerate(poses.tolist())])
        if len(edges):
            s.execute(insert(Edge), [
                {"level_pk": level.id, "u": int(u), "v": int(v), "length_m": float(lengths[j]),
                 "polyline": np.asarray(g.polylines[j], dtype=np.float64).round(4).tolist()}
                for j, (u, v) in enumerate(edges.tolist())])
        return level

    def attach_floorplan(self, site_id: str, level_name: str, plan) -> ImportResult:
        """Store ``plan`` (a :class:`lamp_core.floorplan.FloorPlan`) with the level: a copy of the
        served bundle gets the plan (``floorplan.yaml`` + ``.png``) and is imported as the level's
        next version, so it is versioned, verified and swapped like any map."""
        from lamp_core.bundle import attach_floorplan, read_meta

        try:
            entry = self.registry.get(site_id, level_name)
        except Exception:  # noqa: BLE001 - unknown, or imported but not loadable
            raise ApiError("UNKNOWN_MAP", f"no loaded map for {site_id}/{level_name}: import its bundle first, "
                                          f"then its floor plan") from None
        with self.upload_dir() as tmp:
            work = tmp / "bundle"
            _copy_bundle(Path(entry.bundle_path), read_meta(entry.bundle_path), work)
            attach_floorplan(work, plan)
            return self.import_bundle(work, mode="replace", site_id=site_id, level_name=level_name)

    def delete(self, site_id: str, level_name: str) -> Level:
        from .sharing import claim_version, drop_unused_blobs, set_head

        with self._write_lock:
            with session_scope(self.sessions) as s:
                version = claim_version(s, site_id, level_name)
                level = s.scalar(select(Level).join(Level.site)
                                 .where(Site.site_id == site_id, Level.level_name == level_name))
                if level is None:
                    raise ApiError("UNKNOWN_MAP", f"no map is imported for {site_id}/{level_name}")
                site = level.site
                s.delete(level)
                s.flush()
                remaining = s.scalar(select(func.count()).select_from(Level).where(Level.site_pk == site.id))
                if not remaining:
                    s.delete(site)
                set_head(s, site_id, level_name, max(version, level.version), None)
                drop_unused_blobs(s)
            self.registry.remove(site_id, level_name, version=max(version, level.version))
            if self.metrics is not None:
                self.metrics.map_resident_bytes.labels(site_id=site_id, level_name=level_name).set(0)
            self._update_gauge()
            remove_dir(self.maps_dir / site_id / level_name)
        log.info("deleted %s/%s", site_id, level_name)
        return level

    def _prune_versions(self, level_dir: Path, keep: set[int]) -> None:
        """Remove local copies older than ``keep`` (a newer one may be an import in progress)."""
        for d in level_dir.glob("v*"):
            try:
                n = int(d.name[1:])
            except ValueError:
                continue
            if n < min(keep):
                remove_dir(d)


# ---------------------------------------------------------------------- helpers
def level_row_summary(level: Level) -> dict:
    """``app.viewer_backend.level_summary`` of a level from its database row (no map loaded)."""
    b = level.bounds or {}
    lo, hi = (list(b.get(k) or [0.0, 0.0, 0.0]) for k in ("min", "max"))
    return {"level_name": level.level_name, "elevation_m": float(level.elevation or 0.0),
            "bounds": {"min": dict(zip("xyz", map(float, lo))), "max": dict(zip("xyz", map(float, hi)))},
            "node_count": int(level.node_count or 0), "edge_count": int(level.edge_count or 0),
            "encoder": level.encoder_id, "embedding_dim": int(level.dimension or 0),
            "bundle_version": int(level.version), "simulated": bool(level.simulated)}


def _bundle_sha256(meta: dict) -> str:
    from lamp_core.bundle import bundle_digest

    return bundle_digest(meta)


def _copy_bundle(src: Path, meta: dict, dest: Path) -> None:
    """Copy ``bundle.json`` and the files it lists (regular files only) into ``dest`` atomically."""
    names = ["bundle.json"] + [str(f) for f in meta.get("files", {})]
    for name in names:
        if PurePosixPath(name).name != name or name in (".", ".."):
            raise BundleError(f"bundle.json lists {name!r}: bundle files must be plain names")
        st = os.lstat(src / name) if (src / name).exists() or os.path.islink(src / name) else None
        if st is None:
            raise BundleError(f"{src}: missing file {name!r}")
        if not stat.S_ISREG(st.st_mode):
            raise BundleError(f"{src}: {name!r} is not a regular file (links are refused)")
    with staging_dir(dest) as tmp:
        for name in names:
            shutil.copyfile(src / name, tmp / name, follow_symlinks=False)
        replace_dir(tmp, dest)


def _safe_member_path(dest: Path, name: str) -> Path:
    if not name or "\x00" in name or "\\" in name:
        raise ApiError("BAD_ARCHIVE", f"archive member {name!r} has an invalid name")
    pp = PurePosixPath(name)
    if pp.is_absolute() or any(part == ".." for part in pp.parts) or re.match(r"^[A-Za-z]:", name):
        raise ApiError("BAD_ARCHIVE", f"archive member {name!r} points outside the archive")
    out = (dest / pp).resolve()
    if not out.is_relative_to(dest.resolve()):
        raise ApiError("BAD_ARCHIVE", f"archive member {name!r} points outside the archive")
    return out


def _copy_capped(src: BinaryIO, out: Path, budget: list[int], name: str) -> None:
    with open(out, "wb") as fh:
        while True:
            chunk = src.read(1 << 20)
            if not chunk:
                break
            budget[0] -= len(chunk)
            if budget[0] < 0:
                raise ApiError("PAYLOAD_TOO_LARGE", f"archive expands beyond LAMP_MAX_UPLOAD_BYTES "
                                                    f"(at member {name!r})")
            fh.write(chunk)


def _extract_tar(fileobj: BinaryIO, dest: Path, limit: int) -> None:
    budget = [limit]
    try:
        with tarfile.open(fileobj=fileobj, mode="r:*") as tar:
            for i, m in enumerate(tar):
                if i >= MAX_ARCHIVE_MEMBERS:
                    raise ApiError("BAD_ARCHIVE", f"archive has more than {MAX_ARCHIVE_MEMBERS} members")
                out = _safe_member_path(dest, m.name)
                if m.isdir():
                    out.mkdir(parents=True, exist_ok=True)
                elif m.isreg():
                    out.parent.mkdir(parents=True, exist_ok=True)
                    src = tar.extractfile(m)
                    if src is None:
                        raise ApiError("BAD_ARCHIVE", f"cannot read archive member {m.name!r}")
                    _copy_capped(src, out, budget, m.name)
                else:
                    kind = "link" if (m.issym() or m.islnk()) else "special file"
                    raise ApiError("BAD_ARCHIVE", f"archive member {m.name!r} is a {kind}; only regular "
                                                  f"files and directories are accepted")
    except (tarfile.TarError, EOFError, OSError) as e:
        if is_disk_full(e):  # our disk, not the client's archive: 507 (app.errors)
            raise
        raise ApiError("BAD_ARCHIVE", f"cannot read the tar archive: {e}") from None


def _extract_zip(fileobj: BinaryIO, dest: Path, limit: int) -> None:
    budget = [limit]
    try:
        with zipfile.ZipFile(fileobj) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_ARCHIVE_MEMBERS:
                raise ApiError("BAD_ARCHIVE", f"archive has more than {MAX_ARCHIVE_MEMBERS} members")
            for info in infos:
                mode = (info.external_attr >> 16) & 0o170000
                if mode == stat.S_IFLNK:
                    raise ApiError("BAD_ARCHIVE", f"archive member {info.filename!r} is a link; only regular "
                                                  f"files and directories are accepted")
                if mode not in (0, stat.S_IFREG, stat.S_IFDIR):
                    raise ApiError("BAD_ARCHIVE", f"archive member {info.filename!r} is a special file")
                out = _safe_member_path(dest, info.filename)
                if info.is_dir():
                    out.mkdir(parents=True, exist_ok=True)
                    continue
                out.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(info) as src:
                    _copy_capped(src, out, budget, info.filename)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, NotImplementedError) as e:
        if is_disk_full(e):
            raise
        raise ApiError("BAD_ARCHIVE", f"cannot read the zip archive: {e}") from None


def bundle_archive_bytes(bundle_dir: Path, fmt: str = "tar.gz") -> bytes:
    """Pack a bundle directory as an upload (used by tests and the admin docs)."""
    buf = io.BytesIO()
    bundle_dir = Path(bundle_dir)
    meta = json.loads((bundle_dir / "bundle.json").read_text())
    names = ["bundle.json"] + list(meta.get("files", {}))
    if fmt == "zip":
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for n in names:
                zf.write(bundle_dir / n, f"{bundle_dir.name}/{n}")
    else:
        with tarfile.open(fileobj=buf, mode="w:gz") as tar:
            for n in names:
                tar.add(bundle_dir / n, arcname=f"{bundle_dir.name}/{n}")
    return buf.getvalue()
