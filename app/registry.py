"""The in-memory map registry: one loaded :class:`lamp_core.lampmap.LampMap` per (site, level).

Bundles are loaded (and their node embeddings computed) *outside* the lock; installing a
new version swaps one dict entry under the lock. A query takes a reference to the
:class:`LoadedMap` it looked up and finishes on that object even if a replacement is
installed meanwhile, so replacements never disturb queries in flight.

Versions only move forward: :meth:`MapRegistry.install` refuses an entry older than the one
served (or than a delete it has applied), so a replica that follows the database
(``app.sharing.MapSync``) never answers with a version older than one it has served.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from lamp_core.errors import QueryError

log = logging.getLogger("lamp.registry")


class UnknownSite(QueryError):
    code = "UNKNOWN_SITE"


class UnknownLevel(QueryError):
    code = "UNKNOWN_LEVEL"


class MapUnavailable(QueryError):
    """The level is imported but its bundle failed to load (re-import it)."""

    code = "MAP_UNAVAILABLE"


@dataclass(frozen=True)
class LoadedMap:
    """An immutable registry entry: the map and the database facts about it."""

    site_id: str
    level_name: str
    version: int
    sha256: str
    bundle_path: Path
    map: Any
    """The :class:`lamp_core.lampmap.LampMap`."""
    loaded_at: float = field(default_factory=time.time)


def load_map(path: Path, device: str = "cpu"):
    """Load a bundle and precompute its node embeddings (so the first query is fast)."""
    from lamp_core.bundle import load_bundle

    lamp_map = load_bundle(path, device=device, evaluation=False)  # the explicit baseline is never served
    lamp_map.node_embeddings()
    lamp_map.field_grid(lamp_map.grid_spec())  # the default heatmap's grid, so it answers in milliseconds
    release_free_heap()
    return lamp_map


def release_free_heap() -> None:
    """Give the heap freed by loading (the field's batched evaluation of every node heading and
    grid cell: hundreds of MB on a city level) back to the OS (glibc ``malloc_trim``); elsewhere
    a no-op. Without it the resident size stays at the load's peak."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None and hasattr(libc, "malloc_trim"):
            libc.malloc_trim(0)
    except OSError:  # pragma: no cover - no C library to ask
        pass


class MapRegistry:
    """Thread-safe ``(site_id, level_name) -> LoadedMap``."""

    def __init__(self) -> None:
        self._maps: dict[tuple[str, str], LoadedMap] = {}
        self._lock = threading.Lock()
        self._listeners: list[Callable[[str, str, LoadedMap | None], None]] = []
        self._failed: dict[tuple[str, str], str] = {}
        self._floor: dict[tuple[str, str], int] = {}
        """Per level, the oldest version that may still be installed (the newest served, or one
        past a delete)."""

    # ------------------------------------------------------------------ writes
    def install(self, entry: LoadedMap) -> LoadedMap | None:
        """Make ``entry`` the served map of its level; returns the entry it replaced.

        An entry not newer than the served one (or than an applied delete) is refused: the
        served entry stays and is returned as is.
        """
        key = (entry.site_id, entry.level_name)
        with self._lock:
            old = self._maps.get(key)
            if (old is not None and entry.version <= old.version) or entry.version < self._floor.get(key, 0):
                log.debug("not installing %s/%s v%d (serving v%s)", entry.site_id, entry.level_name,
                          entry.version, old.version if old else "-")
                return old
            self._maps[key] = entry
            self._floor[key] = entry.version
            self._failed.pop(key, None)
        log.info("serving %s/%s version %d", entry.site_id, entry.level_name, entry.version)
        self._notify(entry.site_id, entry.level_name, entry)
        return old

    def remove(self, site_id: str, level_name: str, version: int | None = None) -> LoadedMap | None:
        """Stop serving a level. ``version``: the deleted version (the database's tombstone); a
        served entry newer than it stays."""
        key = (site_id, level_name)
        with self._lock:
            cur = self._maps.get(key)
            if version is not None:
                if cur is not None and cur.version > version:
                    return None
                self._floor[key] = max(self._floor.get(key, 0), version + 1)
            old = self._maps.pop(key, None)
            self._failed.pop(key, None)
        if old is not None:
            log.info("unloaded %s/%s", site_id, level_name)
            self._notify(site_id, level_name, None)
        return old

    def mark_failed(self, site_id: str, level_name: str, why: str) -> None:
        """Record that an imported level could not be loaded (queries get MAP_UNAVAILABLE)."""
        with self._lock:
            if (site_id, level_name) not in self._maps:
                self._failed[(site_id, level_name)] = why

    def failures(self) -> dict[tuple[str, str], str]:
        with self._lock:
            return dict(self._failed)

    def on_change(self, callback: Callable[[str, str, LoadedMap | None], None]) -> Callable[[], None]:
        """Call ``callback(site_id, level_name, entry_or_None)`` after every install/remove."""
        self._listeners.append(callback)
        return lambda: self._listeners.remove(callback) if callback in self._listeners else None

    def _notify(self, site_id: str, level_name: str, entry: LoadedMap | None) -> None:
        for cb in list(self._listeners):
            try:
                cb(site_id, level_name, entry)
            except Exception:  # noqa: BLE001 - a listener must not break a swap
                log.exception("registry listener failed")

    # ------------------------------------------------------------------ reads
    def peek(self, site_id: str, level_name: str) -> LoadedMap | None:
        """The served entry of a level, or None (never raises)."""
        with self._lock:
            return self._maps.get((site_id, level_name))

    def versions(self) -> list[dict[str, Any]]:
        """``[{site_id, level_name, version, sha256}]`` of what this replica serves."""
        return [{"site_id": e.site_id, "level_name": e.level_name, "version": e.version, "sha256": e.sha256}
                for e in self.entries()]

    def get(self, site_id: str, level_name: str) -> LoadedMap:
        with self._lock:
            entry = self._maps.get((site_id, level_name))
            if entry is not None:
                return entry
            why = self._failed.get((site_id, level_name))
            levels = sorted({lv for (s, lv) in list(self._maps) + list(self._failed) if s == site_id})
            sites = sorted({s for (s, _) in self._maps})
        if why is not None:
            raise MapUnavailable(f"the map of {site_id}/{level_name} is imported but failed to load ({why}); "
                                 f"re-import it with PUT /v1/admin/maps/{site_id}/{level_name}")
        if not levels:
            raise UnknownSite(f"no site {site_id!r} is loaded; known sites: {', '.join(sites) or 'none'}",
                              pointer="/site_id")
        raise UnknownLevel(f"site {site_id!r} has no level {level_name!r}; levels: {', '.join(levels)}",
                           pointer="/start/level_name")

    def levels(self, site_id: str) -> dict[str, LoadedMap]:
        with self._lock:
            return {lv: e for (s, lv), e in self._maps.items() if s == site_id}

    def level_names(self, site_id: str) -> list[str]:
        """Levels of a site, loaded or failed."""
        with self._lock:
            return sorted({lv for (s, lv) in list(self._maps) + list(self._failed) if s == site_id})

    def has_site(self, site_id: str) -> bool:
        with self._lock:
            return any(s == site_id for (s, _) in self._maps)

    def entries(self) -> list[LoadedMap]:
        with self._lock:
            return sorted(self._maps.values(), key=lambda e: (e.site_id, e.map.elevation, e.level_name))

    def __len__(self) -> int:
        with self._lock:
            return len(self._maps)
