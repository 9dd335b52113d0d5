"""The in-memory map registry: one loaded :class:`lamp_core.lampmap.LampMap` per (site, level).

Bundles are loaded (and their node embeddings computed) *outside* the lock; installing a
new version swaps one dict entry under the lock. A query takes a reference to the
:class:`LoadedMap` it looked up and finishes on that object even if a replacement is
installed meanwhile, so replacements never disturb queries in flight.

Versions only move forward: :meth:`MapRegistry.install` refuses an entry older than the one
served (or than a delete it has applied), so a replica that follows the database
(``app.sharing.MapSync``) never answers with a version older than one it has served.

**A memory budget** (``LAMP_MAP_MEMORY_MB``, :attr:`MapRegistry.budget_bytes`): the levels held in
memory are bounded by the sum of their :func:`resident_bytes` plus, per level,
:attr:`MapRegistry.level_overhead_bytes` (``LAMP_MAP_LEVEL_OVERHEAD_MB``: what a level costs the
process beyond the arrays it counts, measured by ``benchmarks/bench_many_sites.py``). A level is loaded on its first
use (through :attr:`MapRegistry.loader`, the store's ``load_level``) and, when the resident
levels exceed the budget, the least recently used ones are *evicted*: the registry drops its
reference (a query in flight keeps its own) and remembers the level's served version, so the
level is still known, listed and versioned. A look-up of an evicted level starts its load in a
background thread and waits for it up to :attr:`MapRegistry.load_wait_s`
(``LAMP_MAP_LOAD_WAIT_S``): a load that finishes in time is answered in the same request, a
longer one gets ``503 MAP_LOADING`` with ``Retry-After`` (the last load's duration) while the
load goes on. Without a budget every level stays resident, as before.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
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


class MapLoading(QueryError):
    """The level was evicted under the memory budget and is being loaded again (503 with
    ``Retry-After``: :attr:`retry_after` seconds)."""

    code = "MAP_LOADING"

    def __init__(self, message: str, retry_after: int) -> None:
        super().__init__(message)
        self.retry_after = int(retry_after)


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


def load_map(path: Path, device: str = "cpu", heatmap_grid: bool = True):
    """Load a bundle and build its planner and (``heatmap_grid``) its default heatmap grid, so the
    first query is fast. Under a memory budget the grid is left to the first heatmap: a cold
    query should pay for the map only."""
    from lamp_core.bundle import load_bundle

    lamp_map = load_bundle(path, device=device, evaluation=False)  # the explicit baseline is never served
    lamp_map.planner  # noqa: B018 - built now (coarse caches), so the first query is fast
    if heatmap_grid:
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


def resident_bytes(lamp_map) -> int:
    """Bytes one loaded level holds in memory (``LampMap.resident_nbytes``: the planner's arrays,
    caches and field weights, the heatmap grids); what the budget adds up."""
    fn = getattr(lamp_map, "resident_nbytes", None)
    if callable(fn):
        return int(fn())
    from lamp_core.baselines import ram_nbytes  # a map without the method: count what it holds

    return int(ram_nbytes(lamp_map))


@dataclass
class Evicted:
    """A served level that is not in memory: what is known of it without its map."""

    version: int
    sha256: str
    bundle_path: Path
    summary: dict[str, Any] | None = None
    """``app.viewer_backend.level_summary`` of the map when it was resident (None: never loaded here)."""
    since: float = field(default_factory=time.time)
    nbytes: int = 0
    """Its bytes under the budget when it was resident (0: never loaded here): room made before it loads again."""


class MapRegistry:
    """Thread-safe ``(site_id, level_name) -> LoadedMap``, with resident levels bounded by
    ``budget_bytes`` (None: unbounded) and evicted ones loaded again on use (module doc)."""

    def __init__(self, budget_bytes: int | None = None, load_wait_s: float = 10.0,
                 level_overhead_bytes: int = 0) -> None:
        self._maps: OrderedDict[tuple[str, str], LoadedMap] = OrderedDict()
        """Resident levels, least recently used first."""
        self._lock = threading.Lock()
        self._listeners: list[Callable[[str, str, LoadedMap | None], None]] = []
        self._failed: dict[tuple[str, str], str] = {}
        self._floor: dict[tuple[str, str], int] = {}
        """Per level, the oldest version that may still be installed (the newest served, or one
        past a delete)."""
        self.budget_bytes = budget_bytes if budget_bytes else None
        self.level_overhead_bytes = max(0, int(level_overhead_bytes))
        """Bytes each resident level adds to what its map counts (Python objects, the allocator's
        slack, the service's own state of the level): part of every level's bytes under the budget."""
        self.load_wait_s = float(load_wait_s)
        self.loader: Callable[[str, str], LoadedMap | None] | None = None
        """Loads a level's current version and installs it (``MapStore.load_level``)."""
        self.summarize: Callable[[LoadedMap], dict[str, Any]] | None = None
        """What an evicted level keeps of its map for listings (``app.viewer_backend.level_summary``)."""
        self._bytes: dict[tuple[str, str], int] = {}
        self._evicted: dict[tuple[str, str], Evicted] = {}
        self._loading: dict[tuple[str, str], Future] = {}
        self._pool: ThreadPoolExecutor | None = None
        self.stats = {"hits": 0, "loads": 0, "evictions": 0, "waited_loads": 0, "loading_refusals": 0,
                      "last_load_s": None}

    # ------------------------------------------------------------------ writes
    def install(self, entry: LoadedMap) -> LoadedMap | None:
        """Make ``entry`` the served map of its level; returns the entry it replaced.

        An entry not newer than the served one (or than an applied delete) is refused: the
        served entry stays and is returned as is. Installing may evict the least recently used
        other levels (``budget_bytes``).
        """
        key = (entry.site_id, entry.level_name)
        nbytes = resident_bytes(entry.map) + self.level_overhead_bytes
        with self._lock:
            old = self._maps.get(key)
            if (old is not None and entry.version <= old.version) or entry.version < self._floor.get(key, 0):
                log.debug("not installing %s/%s v%d (serving v%s)", entry.site_id, entry.level_name,
                          entry.version, old.version if old else "-")
                return old
            self._maps[key] = entry
            self._maps.move_to_end(key)
            self._bytes[key] = nbytes
            self._evicted.pop(key, None)
            self._floor[key] = entry.version
            self._failed.pop(key, None)
            evicted = self._enforce_budget(keep=key)
        log.info("serving %s/%s version %d", entry.site_id, entry.level_name, entry.version)
        for k, e in evicted:
            log.info("evicted %s/%s v%d (LAMP_MAP_MEMORY_MB)", k[0], k[1], e.version)
        if evicted:
            del e
            self._free(evicted)
        self._notify(entry.site_id, entry.level_name, entry)
        return old

    @staticmethod
    def _free(evicted: list[tuple[tuple[str, str], LoadedMap]]) -> None:
        """Let go of evicted maps at once (outside the lock)."""
        evicted.clear()
        # A map holds reference cycles (field modules, planner): without a full collection an
        # evicted one waits for a rare generation-2 pass, and RSS grew by a level per eviction
        # (measured: 8 loads in a 2-level budget, 587 -> 647 MB; with this, flat at 587 MB).
        gc.collect()
        release_free_heap()

    def _enforce_budget(self, keep: tuple[str, str], reserve: int = 0) -> list[tuple[tuple[str, str], LoadedMap]]:
        """Evict least recently used levels (never ``keep``) until the resident bytes and ``reserve``
        (room for a level about to load) fit the budget; under the lock. Returns what was evicted."""
        out: list[tuple[tuple[str, str], LoadedMap]] = []
        if self.budget_bytes is None:
            return out
        while sum(self._bytes.values()) + reserve > self.budget_bytes:
            victim = next((k for k in self._maps if k != keep), None)
            if victim is None:  # one level larger than the budget: it stays alone
                break
            e = self._maps.pop(victim)
            nbytes = self._bytes.pop(victim, 0)
            summary = None
            if self.summarize is not None:
                try:
                    summary = self.summarize(e)
                except Exception:  # noqa: BLE001 - a listing detail
                    summary = None
            self._evicted[victim] = Evicted(e.version, e.sha256, e.bundle_path, summary, nbytes=nbytes)
            self.stats["evictions"] += 1
            out.append((victim, e))
        return out

    def register_evicted(self, site_id: str, level_name: str, version: int, sha256: str, bundle_path: Path,
                         summary: dict[str, Any] | None = None) -> None:
        """Know a served level without loading it (start-up under a budget: loaded on first use)."""
        key = (site_id, level_name)
        with self._lock:
            if key in self._maps or version < self._floor.get(key, 0):
                return
            self._evicted[key] = Evicted(int(version), sha256, Path(bundle_path), summary)
            self._floor[key] = int(version)

    def remove(self, site_id: str, level_name: str, version: int | None = None) -> LoadedMap | None:
        """Stop serving a level. ``version``: the deleted version (the database's tombstone); a
        served entry newer than it stays."""
        key = (site_id, level_name)
        with self._lock:
            cur = self._maps.get(key)
            ev = self._evicted.get(key)
            known = cur.version if cur is not None else (ev.version if ev is not None else None)
            if version is not None:
                if known is not None and known > version:
                    return None
                self._floor[key] = max(self._floor.get(key, 0), version + 1)
            old = self._maps.pop(key, None)
            self._bytes.pop(key, None)
            was_evicted = self._evicted.pop(key, None) is not None
            self._failed.pop(key, None)
        if old is not None or was_evicted:
            log.info("unloaded %s/%s", site_id, level_name)
            self._notify(site_id, level_name, None)
        return old

    def mark_failed(self, site_id: str, level_name: str, why: str) -> None:
        """Record that an imported level could not be loaded (queries get MAP_UNAVAILABLE)."""
        with self._lock:
            if (site_id, level_name) not in self._maps:
                self._failed[(site_id, level_name)] = why
                self._evicted.pop((site_id, level_name), None)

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

    # ------------------------------------------------------------------ loading on use
    def _load(self, key: tuple[str, str]) -> Future:
        """The load of an evicted level: the one in flight, or a new one on the loader thread."""
        with self._lock:
            fut = self._loading.get(key)
            if fut is not None:
                return fut
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lamp-load")
            fut = self._pool.submit(self._run_load, key)
            self._loading[key] = fut
            return fut

    def _run_load(self, key: tuple[str, str]) -> LoadedMap | None:
        t0 = time.perf_counter()
        try:
            if self.loader is None:
                raise RuntimeError("the registry has no loader")
            with self._lock:
                entry = self._maps.get(key)
                ev = self._evicted.get(key)
                # Room first: loading before evicting held the budget plus one level at the peak.
                made = self._enforce_budget(keep=key, reserve=ev.nbytes) if entry is None and ev is not None else []
            if made:
                log.info("evicted %d level(s) to make room for %s/%s", len(made), key[0], key[1])
                self._free(made)
            if entry is None:
                entry = self.loader(*key)
            self.stats["loads"] += 1
            self.stats["last_load_s"] = round(time.perf_counter() - t0, 3)
            log.info("loaded %s/%s on use in %.2f s", key[0], key[1], time.perf_counter() - t0)
            return entry
        finally:
            with self._lock:
                self._loading.pop(key, None)

    def retry_after_s(self) -> int:
        """Seconds a client is told to wait for a level being loaded (the last load's duration)."""
        last = self.stats["last_load_s"]
        return max(1, math.ceil(last if last is not None else 2.0))

    # ------------------------------------------------------------------ reads
    def peek(self, site_id: str, level_name: str) -> LoadedMap | None:
        """The resident entry of a level, or None (never raises, never loads)."""
        with self._lock:
            return self._maps.get((site_id, level_name))

    def known_version(self, site_id: str, level_name: str) -> int | None:
        """The version served for a level, resident or evicted (None: not served)."""
        with self._lock:
            e = self._maps.get((site_id, level_name))
            if e is not None:
                return e.version
            ev = self._evicted.get((site_id, level_name))
            return ev.version if ev is not None else None

    def versions(self) -> list[dict[str, Any]]:
        """``[{site_id, level_name, version, sha256, resident}]`` of what this replica serves."""
        with self._lock:
            rows = [{"site_id": k[0], "level_name": k[1], "version": e.version, "sha256": e.sha256, "resident": True}
                    for k, e in self._maps.items()]
            rows += [{"site_id": k[0], "level_name": k[1], "version": e.version, "sha256": e.sha256,
                      "resident": False} for k, e in self._evicted.items()]
        return sorted(rows, key=lambda r: (r["site_id"], r["level_name"]))

    def get(self, site_id: str, level_name: str, wait: float | None = -1.0) -> LoadedMap:
        """The served entry of a level; an evicted level is loaded (waiting ``wait`` seconds, the
        default :attr:`load_wait_s`, None: until done; past it :class:`MapLoading`)."""
        key = (site_id, level_name)
        with self._lock:
            entry = self._maps.get(key)
            if entry is not None:
                self._maps.move_to_end(key)
                self.stats["hits"] += 1
                return entry
            evicted = key in self._evicted
        if evicted:
            return self._get_evicted(key, self.load_wait_s if wait is not None and wait < 0 else wait)
        with self._lock:
            why = self._failed.get(key)
            levels = sorted({lv for (s, lv) in list(self._maps) + list(self._failed) + list(self._evicted)
                             if s == site_id})
            sites = sorted({s for (s, _) in list(self._maps) + list(self._evicted)})
        if why is not None:
            raise MapUnavailable(f"the map of {site_id}/{level_name} is imported but failed to load ({why}); "
                                 f"re-import it with PUT /v1/admin/maps/{site_id}/{level_name}")
        if not levels:
            raise UnknownSite(f"no site {site_id!r} is loaded; known sites: {', '.join(sites) or 'none'}",
                              pointer="/site_id")
        raise UnknownLevel(f"site {site_id!r} has no level {level_name!r}; levels: {', '.join(levels)}",
                           pointer="/start/level_name")

    def _get_evicted(self, key: tuple[str, str], wait: float | None) -> LoadedMap:
        fut = self._load(key)
        try:
            entry = fut.result(timeout=wait)
        except FutureTimeout:
            self.stats["loading_refusals"] += 1
            raise MapLoading(f"the map of {key[0]}/{key[1]} is being loaded into memory (it was evicted under "
                             f"LAMP_MAP_MEMORY_MB); retry in {self.retry_after_s()} s",
                             retry_after=self.retry_after_s()) from None
        except Exception as e:  # noqa: BLE001 - the loader recorded the failure
            raise MapUnavailable(f"the map of {key[0]}/{key[1]} failed to load ({type(e).__name__}: {e})") from None
        self.stats["waited_loads"] += 1
        if entry is None:  # deleted meanwhile
            return self.get(*key, wait=0)
        with self._lock:
            cur = self._maps.get(key)
            if cur is not None:
                self._maps.move_to_end(key)
        return cur if cur is not None else entry

    def levels(self, site_id: str) -> dict[str, LoadedMap]:
        """The site's levels, each loaded if evicted (a joined site needs all of them)."""
        with self._lock:
            names = {lv for (s, lv) in list(self._maps) + list(self._evicted) if s == site_id}
        out = {}
        for lv in sorted(names):
            try:
                out[lv] = self.get(site_id, lv, wait=None)
            except QueryError:
                continue
        return out

    def level_names(self, site_id: str) -> list[str]:
        """Levels of a site: resident, evicted or failed."""
        with self._lock:
            return sorted({lv for (s, lv) in list(self._maps) + list(self._failed) + list(self._evicted)
                           if s == site_id})

    def has_site(self, site_id: str) -> bool:
        with self._lock:
            return any(s == site_id for (s, _) in list(self._maps) + list(self._evicted))

    def entries(self) -> list[LoadedMap]:
        """Resident entries (an evicted level is not loaded by listing)."""
        with self._lock:
            return sorted(self._maps.values(), key=lambda e: (e.site_id, e.map.elevation, e.level_name))

    def resident_total(self) -> int:
        """Bytes of the resident levels, summed."""
        with self._lock:
            return sum(self._bytes.values())

    def evicted(self) -> dict[tuple[str, str], Evicted]:
        with self._lock:
            return dict(self._evicted)

    def memory(self) -> dict[str, Any]:
        """``/healthz``'s ``memory``: the budget, resident bytes per level, evicted levels, counters."""
        with self._lock:
            resident = [{"site_id": k[0], "level_name": k[1], "version": e.version,
                         "bytes": self._bytes.get(k, 0)} for k, e in self._maps.items()]
            evicted = [{"site_id": k[0], "level_name": k[1], "version": e.version} for k, e in self._evicted.items()]
            stats = dict(self.stats)
            loading = [f"{k[0]}/{k[1]}" for k in self._loading]
        return {"budget_bytes": self.budget_bytes, "resident_bytes": sum(r["bytes"] for r in resident),
                "level_overhead_bytes": self.level_overhead_bytes,
                "load_wait_s": self.load_wait_s, "resident": resident, "evicted": sorted(
                    evicted, key=lambda r: (r["site_id"], r["level_name"])), "loading": loading, **stats}

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    def __len__(self) -> int:
        with self._lock:
            return len(self._maps)
