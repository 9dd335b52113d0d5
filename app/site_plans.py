"""Site files in the service: import (validated against the served maps), versioned storage in
the database (``site_plans``), and the joined multi-level :class:`lamp_core.site.Site` that
``POST /v1/query`` routes on when a site has a site file.

A site file may be imported once every level it declares is imported; it must declare every
imported level of the site. Its lift doors and stair ends are checked against those maps
(off the map -> ``BAD_SITE``), as is the one-encoder rule. The joined site is rebuilt lazily
whenever the site file's version or any level's map version changes, so a replaced map is
never routed on stale.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from lamp_core.errors import LampError
from lamp_core.site import Site, SiteError, SiteSpec, parse_site, read_site_text

from .db import session_scope
from .errors import ApiError, api_error_from_lamp, database_unavailable, is_database_outage
from .models import SitePlan
from .registry import MapLoading, MapRegistry

log = logging.getLogger("lamp.site_plans")

MAX_SITE_FILE_BYTES = 1 << 20
"""Largest accepted site file (1 MiB: a site file lists transitions, not maps)."""
REFRESH_S = 5.0
"""A cached site file is re-read from the database after this many seconds, so a replica sees a site
file another replica imported (one indexed SELECT per site every few seconds, off the query path)."""


class SitePlans:
    """Current site file of every site (cached), and the joined site built on the served maps.

    Queries read the cache only: once a site's plan is known, an expired entry keeps answering while
    one background thread re-reads it, so a query never waits on (or fails with) the database. Only
    the first look-up of a site reads the database in the request (503 ``DATABASE_UNAVAILABLE`` when
    it cannot be reached)."""

    def __init__(self, sessions: sessionmaker[Session], registry: MapRegistry, refresh_s: float = REFRESH_S) -> None:
        self.sessions = sessions
        self.registry = registry
        self.refresh_s = refresh_s
        self._lock = threading.Lock()
        self._plans: dict[str, tuple[float, tuple[int, SiteSpec] | None]] = {}
        self._sites: dict[str, tuple[tuple, Site]] = {}
        self._refreshing: set[str] = set()
        self._generation = 0
        """Bumped by :meth:`forget`: a read that started before it does not overwrite the cache."""
        self.refresh_errors = 0
        """Background re-reads that failed (the database was away); the cached plan kept answering."""

    # ------------------------------------------------------------------ storage
    def current(self, site_id: str) -> tuple[int, SiteSpec] | None:
        """``(version, spec)`` of the site's current site file, or None (cached: refreshed on import and,
        in the background, every ``refresh_s`` seconds; the document is parsed again only when the
        version changed)."""
        with self._lock:
            cached = self._plans.get(site_id)
            stale = cached is not None and time.monotonic() - cached[0] >= self.refresh_s
            start = stale and site_id not in self._refreshing
            if start:
                self._refreshing.add(site_id)
        if cached is None:
            try:
                return self._read(site_id, None)
            except SQLAlchemyError as e:
                if is_database_outage(e):
                    raise database_unavailable() from e
                raise
        if start:
            threading.Thread(target=self._refresh, args=(site_id, cached), name=f"lamp-site-plan-{site_id}",
                             daemon=True).start()
        return cached[1]

    def _read(self, site_id: str, cached: tuple[float, tuple[int, SiteSpec] | None] | None):
        now = time.monotonic()
        with self._lock:
            generation = self._generation
        with session_scope(self.sessions) as s:
            version = s.scalar(select(func.max(SitePlan.version)).where(SitePlan.site_id == site_id))
            if version is None:
                hit = None
            elif cached is not None and cached[1] is not None and cached[1][0] == version:
                hit = cached[1]
            else:
                row = s.get(SitePlan, (site_id, version))
                hit = (version, parse_site(row.document, f"site_plans {site_id} v{version}"))
        with self._lock:
            if self._generation == generation:  # not forgotten (an import) meanwhile
                self._plans[site_id] = (now, hit)
        return hit

    def _refresh(self, site_id: str, cached) -> None:
        try:
            self._read(site_id, cached)
        except Exception as e:  # noqa: BLE001 - the database may be away: keep the cached plan, retry later
            self.refresh_errors += 1
            with self._lock:
                if self._plans.get(site_id) is cached:
                    self._plans[site_id] = (time.monotonic(), cached[1])
            log.warning("site file of %s not re-read (%s: %s); serving the cached one", site_id, type(e).__name__,
                        str(e).splitlines()[0][:200] if str(e) else "")
        finally:
            with self._lock:
                self._refreshing.discard(site_id)

    def forget(self, site_id: str | None = None) -> None:
        """Drop cached plans (all, or one site's), e.g. after another replica imported one."""
        with self._lock:
            self._generation += 1
            if site_id is None:
                self._plans.clear()
                self._sites.clear()
            else:
                self._plans.pop(site_id, None)
                self._sites.pop(site_id, None)

    def import_text(self, site_id: str, text: str | bytes, source: str = "site file") -> dict[str, Any]:
        """Validate a site file against the site's served maps and store it as the next version."""
        raw = text.encode() if isinstance(text, str) else bytes(text)
        if len(raw) > MAX_SITE_FILE_BYTES:
            raise ApiError("PAYLOAD_TOO_LARGE", f"the site file has {len(raw)} bytes; the limit is "
                                                f"{MAX_SITE_FILE_BYTES}")
        try:
            body = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ApiError("BAD_SITE", f"{source}: not UTF-8 (byte {e.start})",
                           errors=[{"pointer": "", "detail": "not UTF-8"}]) from None
        try:
            spec = read_site_text(body, source)
            if spec.site != site_id:
                raise SiteError(f"is {spec.site!r} but the file is imported for site {site_id!r}", file=source,
                                field="site")
            entries = self.registry.levels(site_id)
            if not entries:
                raise ApiError("UNKNOWN_SITE", f"no site {site_id!r} is loaded: import its level maps first "
                                               f"(PUT /v1/admin/maps/{site_id}/<level>)")
            missing = [lv for lv in spec.levels if lv not in entries]
            if missing:
                raise SiteError(f"level {missing[0]!r} has no imported map (imported: {', '.join(sorted(entries))})",
                                file=source, entry=f"levels.{missing[0]}")
            undeclared = sorted(set(entries) - set(spec.levels))
            if undeclared:
                raise SiteError(f"the site has an imported level {undeclared[0]!r} that the file does not declare",
                                file=source, entry="levels", field=undeclared[0])
            Site(spec, {lv: entries[lv].map for lv in spec.levels})  # doors on the maps, one encoder
        except LampError as e:
            raise api_error_from_lamp(e) from None
        doc = spec.to_dict(with_bundles=False)
        with session_scope(self.sessions) as s:
            last = s.scalar(select(func.max(SitePlan.version)).where(SitePlan.site_id == site_id)) or 0
            row = SitePlan(site_id=site_id, version=last + 1, document=doc,
                           sha256=hashlib.sha256(raw).hexdigest(), source=source[:255])
            s.add(row)
            version = last + 1
        self.forget(site_id)
        log.info("site file of %s imported as version %d (%d lifts, %d stairs)", site_id, version,
                 len(spec.lifts), len(spec.stairs))
        return {"site_id": site_id, "site_version": version, "levels": spec.level_names_by_elevation(),
                "transitions": spec.transitions()}

    # ------------------------------------------------------------------ serving
    def site(self, site_id: str) -> tuple[Site, int, dict[str, int]] | None:
        """The joined site on the served maps: ``(site, site file version, {level: map version})``,
        or None when the site has no site file."""
        plan = self.current(site_id)
        if plan is None:
            return None
        version, spec = plan
        entries = {}
        for lv in spec.levels:
            try:
                entries[lv] = self.registry.get(site_id, lv)
            except MapLoading:  # evicted under the memory budget, loading: 503 MAP_LOADING as is
                raise
            except LampError as e:  # a declared level was deleted or failed to load
                raise ApiError("MAP_UNAVAILABLE", f"the site file v{version} of {site_id!r} declares level {lv!r}, "
                                                  f"which has no served map ({e}); re-import that level's map or a "
                                                  f"site file without it", status=503,
                               headers={"Retry-After": "30"}) from None
        key = (version, tuple(sorted((lv, e.version, id(e.map)) for lv, e in entries.items())))
        with self._lock:
            hit = self._sites.get(site_id)
            if hit is not None and hit[0] == key:
                return hit[1], version, {lv: e.version for lv, e in entries.items()}
        try:
            site = Site(spec, {lv: e.map for lv, e in entries.items()})
        except LampError as e:  # a replaced map no longer fits the stored site file
            raise ApiError("MAP_UNAVAILABLE", f"the site file v{version} of {site_id!r} does not fit the served "
                                              f"maps ({e}); re-import the site file", status=503,
                           headers={"Retry-After": "30"}) from None
        with self._lock:
            self._sites[site_id] = (key, site)
        return site, version, {lv: e.version for lv, e in entries.items()}

    def transitions(self, site_id: str) -> tuple[int | None, list[dict[str, Any]]]:
        plan = self.current(site_id)
        return (None, []) if plan is None else (plan[0], plan[1].transitions())
