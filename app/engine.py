"""The query engine behind ``POST /v1/query`` and the viewer (:mod:`app.viewer_backend`).

It keeps only what the service adds to the query contract of :mod:`lamp_core.query`:
the registry lookup (a replacement installed meanwhile does not affect a query in flight),
the text-embedding cache, the service's limits, metrics, and the mapping of domain errors
(``LampError`` codes become problems in ``app.errors``). Goal resolution, start parsing and
the answer are ``lamp_core.query.run_query``'s, so ``lamp query`` prints the same JSON.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections import OrderedDict
from typing import Any, Callable

import numpy as np

from lamp_core.errors import LampError
from lamp_core.query import QueryHooks, check_text, plan_on_map, run_query
from lamp_core.site import Site

from .batcher import QueryBatcher
from .errors import ApiError, not_ready
from .live import LiveFeed
from .registry import LoadedMap, MapRegistry
from .schemas import QueryRequest
from .settings import Settings

log = logging.getLogger("lamp.engine")

_THREAD = threading.local()


# ---------------------------------------------------------------------- engine
class QueryEngine:
    """Answers :class:`QueryRequest` objects on the maps of a :class:`MapRegistry`."""

    def __init__(self, settings: Settings, registry: MapRegistry, metrics=None, feed: LiveFeed | None = None,
                 is_ready: Callable[[], bool] | None = None, text_cache_size: int = 4096) -> None:
        self.settings = settings
        self.registry = registry
        self.metrics = metrics
        self.feed = feed or LiveFeed()
        self.is_ready = is_ready or (lambda: True)
        self._text_cache: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()
        self._text_cache_size = text_cache_size
        self._heatmap_cache: OrderedDict[tuple, Any] = OrderedDict()
        """Recent heatmaps (keyed by map version, so a replaced map is never served stale)."""
        self._cache_lock = threading.Lock()
        self._heatmap_slots = threading.BoundedSemaphore(settings.heatmap_concurrency)
        """At most ``LAMP_HEATMAP_CONCURRENCY`` heatmaps are computed at once; more get 503."""
        self.batcher: QueryBatcher | None = None
        """Batches concurrent queries (``LAMP_BATCH_MAX_SIZE`` > 1); None answers each alone."""
        if settings.batch_max_size > 1:
            self.batcher = QueryBatcher(settings.batch_max_size, settings.batch_wait_ms, settings.batch_workers)
        self.sites = None
        """``app.site_plans.SitePlans``: sites with a site file are answered across their levels."""

    # ------------------------------------------------------------------ lookup
    def resolve(self, site_id: str, level_name: str | None) -> LoadedMap:
        """The registry entry for a query's site and start level (``level_name`` optional on
        one-level sites)."""
        if not self.registry.has_site(site_id) and not self.is_ready():
            raise not_ready()
        if level_name is None:
            names = self.registry.level_names(site_id)
            if len(names) > 1:
                raise ApiError("UNKNOWN_LEVEL", f"site {site_id!r} has several levels "
                                                f"({', '.join(names)}): give start.level_name",
                               errors=[{"pointer": "/start/level_name", "detail": "required on this site"}])
            level_name = names[0] if names else ""
        return self.registry.get(site_id, level_name)

    # ------------------------------------------------------------------ goals
    def embed_text(self, encoder_id: str, text: str) -> np.ndarray:
        """Unit embedding ``[d]`` of ``text`` by the encoder ``encoder_id`` (LRU-cached)."""
        key = (encoder_id, text)
        with self._cache_lock:
            hit = self._text_cache.get(key)
            if hit is not None:
                self._text_cache.move_to_end(key)
                return hit
        from lamp_core.encoders import get_encoder

        enc = get_encoder(encoder_id, device=self.settings.device)
        z = np.asarray(enc.embed_text([text]), dtype=np.float32)[0]  # [d]
        with self._cache_lock:
            self._text_cache[key] = z
            while len(self._text_cache) > self._text_cache_size:
                self._text_cache.popitem(last=False)
        return z

    def check_text(self, text: str, pointer: str = "/goal/text") -> str:
        """``text`` stripped, within ``LAMP_MAX_TEXT_LENGTH`` (QueryError otherwise)."""
        return check_text(text, self.settings.max_text_length, pointer)

    # ------------------------------------------------------------------ heatmap limits
    @contextlib.contextmanager
    def heatmap_slot(self, lamp_map):
        """Hold one of the ``LAMP_HEATMAP_CONCURRENCY`` heatmap slots (503 ``HEATMAP_BUSY`` with
        ``Retry-After`` when none is free: a burst of heatmaps must not starve queries), with
        the map's grid cache sized by ``LAMP_HEATMAP_CACHE_BYTES``."""
        from lamp_core.grid import GridConfig

        if not self._heatmap_slots.acquire(blocking=False):
            if self.metrics is not None:
                self.metrics.outcome("HEATMAP_BUSY")
            raise ApiError("HEATMAP_BUSY", f"{self.settings.heatmap_concurrency} heatmap(s) are being computed; "
                                           f"retry shortly (LAMP_HEATMAP_CONCURRENCY)", headers={"Retry-After": "1"})
        try:
            want = GridConfig(max_bytes=self.settings.heatmap_max_bytes, cache_bytes=self.settings.heatmap_cache_bytes)
            if lamp_map.grid_config != want:
                lamp_map.configure_grids(want)
            yield
        finally:
            self._heatmap_slots.release()

    # ------------------------------------------------------------------ query
    def _thread_setup(self) -> None:
        """Apply ``LAMP_TORCH_THREADS`` to the calling worker thread (torch keeps the setting per
        thread once a thread has used it)."""
        n = self.settings.resolved_torch_threads
        if n > 0 and not getattr(_THREAD, "torch_threads_set", False):
            import torch

            if torch.get_num_threads() != n:
                torch.set_num_threads(n)
            _THREAD.torch_threads_set = True

    def query(self, req: QueryRequest, *, publish: bool = False) -> dict[str, Any]:
        """Answer one query (the dict of ``lamp_core.query.answer``; routes validate it with
        ``QueryResponse``); records metrics; publishes to live subscribers when ``publish``."""
        self._thread_setup()
        try:
            resp = self._query(req)
            if self._swapped_meanwhile(req, resp):  # answer on the version now served, never an older one
                resp = self._query(req)
        except (ApiError, LampError) as e:
            if self.metrics is not None:
                self.metrics.outcome(getattr(e, "code", "LAMP_ERROR"))
            log.info("query on %s refused: %s", req.site_id, getattr(e, "code", "LAMP_ERROR"))
            raise
        except Exception:
            if self.metrics is not None:
                self.metrics.outcome("INTERNAL")
            raise
        if self.metrics is not None:
            self.metrics.outcome(None)
            self.metrics.observe_stages(resp["timing_ms"])
        log.info("query %s on %s/%s v%s: goal node %d, score %.3f, %.1f ms", resp["query_id"], resp["site_id"],
                 resp["level_name"], resp["map_version"], resp["goal"]["node_id"], resp["goal"]["score"],
                 resp["timing_ms"]["total"])
        if publish:
            self.feed.publish(req.model_dump(mode="json"), resp)
        return resp

    def _swapped_meanwhile(self, req: QueryRequest, resp: dict[str, Any]) -> bool:
        """True when a newer version of the answer's map was installed while the query ran (a
        swap, here or through another replica): other queries may already have been answered
        on it, so this one is answered again rather than with the older version."""
        if resp.get("site_version") is not None:  # a cross-level answer: several maps, no one version
            return False
        entry = self.registry.peek(req.site_id, resp.get("level_name") or "")
        return entry is not None and entry.version > int(resp.get("map_version") or 0)

    def _query(self, req: QueryRequest) -> dict[str, Any]:
        opts = req.options
        if opts.top_k > self.settings.max_top_k:
            raise ApiError("BAD_OPTIONS", f"options.top_k = {opts.top_k} exceeds the limit "
                                          f"{self.settings.max_top_k} (LAMP_MAX_TOP_K)",
                           errors=[{"pointer": "/options/top_k", "detail": f"at most {self.settings.max_top_k}"}])
        site, site_version, map_versions = self.target(req.site_id, req.start.level_name)
        s = self.settings
        hooks = QueryHooks(embed_text=lambda text: self.embed_text(site.encoder_id, text), plan=self.plan)
        return run_query(site, req.contract_dict(), hooks=hooks, site_id=req.site_id, site_version=site_version,
                         map_versions=map_versions, device=s.device, max_text_length=s.max_text_length,
                         max_start_distance_m=s.max_start_distance_m)

    def target(self, site_id: str, level_name: str | None) -> tuple[Site, int | None, dict[str, int]]:
        """What a query on ``site_id`` searches: ``(site, site file version, map version per level)`` —
        the site file's levels when it has one, else the served level as a one-level site."""
        entry = self.resolve(site_id, level_name)  # UNKNOWN_SITE / UNKNOWN_LEVEL / NOT_READY first
        got = self.sites.site(site_id) if self.sites is not None else None
        if got is not None:
            return got
        return Site.single(entry.map), None, {entry.level_name: entry.version}

    def plan(self, lamp_map, z: np.ndarray, start_pose: np.ndarray, **planner_options):
        """The engine's one call into a map: the two-stage search for unit goal ``z [d]`` from the
        camera pose ``start_pose [7]`` (``QueryResult``)."""
        if self.batcher is not None:  # queries arriving together for one map run as one batch
            return self.batcher.query(lamp_map, z, start_pose, **planner_options)
        return plan_on_map(lamp_map, z, start_pose, **planner_options)

    # ------------------------------------------------------------------ heatmap
    def heatmap(self, site_id: str, level_name: str, text: str, *, height: float | None, resolution: float,
                max_cells: int | None = None):
        """``(entry, Heatmap)`` of the cosine to ``text`` over a grid of the level."""
        self._thread_setup()
        entry = self.resolve(site_id, level_name)
        cells = min(max_cells or self.settings.max_heatmap_cells, self.settings.max_heatmap_cells)
        text = self.check_text(text, pointer="/query/text")
        key = (entry.site_id, entry.level_name, entry.version, text, height, float(resolution), cells)
        with self._cache_lock:
            hit = self._heatmap_cache.get(key)
            if hit is not None:
                self._heatmap_cache.move_to_end(key)
                return entry, hit
        z = self.embed_text(entry.map.encoder_id, text)
        with self.heatmap_slot(entry.map):
            hm = entry.map.similarity_grid(z, height=height, resolution=resolution, max_cells=cells,
                                           max_bytes=self.settings.heatmap_max_bytes)
        if self.metrics is not None:
            self.metrics.heatmaps_total.inc()
        with self._cache_lock:
            self._heatmap_cache[key] = hm
            while len(self._heatmap_cache) > 16:
                self._heatmap_cache.popitem(last=False)
        return entry, hm

