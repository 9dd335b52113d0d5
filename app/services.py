"""The service's long-lived objects, created once per app and reached by routes through
``request.app.state.services``; plus the start-up sequence (load maps, build the demo,
start the viewer) that runs in a background thread after the server has bound."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from .engine import QueryEngine
from .errors import ApiError
from .live import LiveFeed
from .metrics import Metrics
from .db import exclusive
from .registry import MapRegistry
from .settings import Settings
from .sharing import MapSync
from .store import MapStore
from .viewer_backend import ServiceViewerBackend
from . import slots

log = logging.getLogger("lamp.service")


class Readiness:
    """Start-up state: ``starting`` -> ``loading`` -> (``building_demo``) -> ``ready`` | ``failed``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.state = "starting"
        self.detail = "the service is starting"
        self.since = time.time()
        self.event = threading.Event()
        self.stage: str | None = None
        """What the demo build is doing now (``simulating``, ``training L1``, ...), or None."""
        self.progress: float | None = None
        """Fraction of the demo build done, in [0, 1] (None outside a build)."""
        self.listeners: list[Callable[[str, str], None]] = []
        """Called with ``(state, detail)`` after each change (the worker's ready marker, ``app.slots``)."""

    def set(self, state: str, detail: str) -> None:
        with self._lock:
            self.state, self.detail, self.since = state, detail, time.time()
            if state != "building_demo":
                self.stage = self.progress = None
            for fn in self.listeners:  # under the lock: markers are written in the order of the states
                fn(state, detail)
        if state in ("ready", "failed"):
            self.event.set()
        log.info("readiness: %s (%s)", state, detail)

    def set_progress(self, stage: str, fraction: float) -> None:
        """Demo build progress (``/readyz`` and the viewer report it)."""
        with self._lock:
            self.stage, self.progress = stage, round(min(max(float(fraction), 0.0), 1.0), 3)

    def report(self) -> dict:
        """``{"state", "detail", "stage", "progress"}`` as ``/readyz`` and the viewer show them."""
        with self._lock:
            return {"state": self.state, "detail": self.detail, "stage": self.stage, "progress": self.progress}

    @property
    def ready(self) -> bool:
        return self.state == "ready"

    def wait(self, timeout: float | None = None) -> bool:
        self.event.wait(timeout)
        return self.ready


@dataclass
class Services:
    settings: Settings
    db: Engine
    sessions: sessionmaker[Session]
    metrics: Metrics
    registry: MapRegistry
    store: MapStore
    engine: QueryEngine
    backend: ServiceViewerBackend
    readiness: Readiness = field(default_factory=Readiness)
    demo_example: dict[str, Any] | None = None
    """A query that works on the served demo site (fills the /docs examples)."""
    viewer: Any = None
    viewer_error: str | None = None
    load_failures: list[str] = field(default_factory=list)
    sync: MapSync | None = None
    """Follows swaps made by other replicas on the same database (``app.sharing``)."""
    _thread: threading.Thread | None = None
    _torch_threads_before: int | None = None
    torch_threads: dict[str, Any] | None = None
    """The service's torch thread choice (``lamp_core.threads.ThreadChoice``), once ready."""

    @classmethod
    def create(cls, settings: Settings, db: Engine, sessions: sessionmaker[Session]) -> "Services":
        metrics = Metrics()
        budget = settings.map_memory_mb << 20 if settings.map_memory_mb else None
        registry = MapRegistry(budget_bytes=budget, load_wait_s=settings.map_load_wait_s,
                               level_overhead_bytes=int(settings.map_level_overhead_mb * (1 << 20)))
        readiness = Readiness()
        if settings.worker_slot is not None:  # one of lamp serve's workers: others read its state (app.slots)
            slot, wdir = settings.worker_slot, settings.resolved_data_dir / "workers"
            readiness.listeners.append(lambda state, detail: slots.write_marker(wdir, slot, state, detail))
            slots.write_marker(wdir, slot, readiness.state, readiness.detail)
        store = MapStore(settings, sessions, registry, metrics)
        registry.loader = store.load_level  # evicted levels load on use (LAMP_MAP_MEMORY_MB)
        from .viewer_backend import level_summary

        registry.summarize = level_summary
        engine = QueryEngine(settings, registry, metrics, LiveFeed(), is_ready=lambda: readiness.ready)
        from .site_plans import SitePlans

        engine.sites = SitePlans(sessions, registry)
        return cls(settings=settings, db=db, sessions=sessions, metrics=metrics, registry=registry, store=store,
                   engine=engine, backend=ServiceViewerBackend(registry, engine, readiness), readiness=readiness,
                   sync=MapSync(store, db, settings.sync_interval_s, listen=settings.listen))

    def serve_readiness(self) -> dict[str, Any] | None:
        """Every worker's start-up state when this process is one of ``lamp serve``'s workers
        (:func:`app.slots.serve_readiness`), else None."""
        s = self.settings
        if s.worker_slot is None or s.workers <= 1:
            return None
        return slots.serve_readiness(s.resolved_data_dir / "workers", s.workers, s.worker_slot,
                                       self.readiness.report())

    # ------------------------------------------------------------------ start-up
    def start_background(self) -> None:
        self._thread = threading.Thread(target=self._warm_up, name="lamp-startup", daemon=True)
        self._thread.start()

    def _warm_up(self) -> None:
        rd = self.readiness
        self._start_viewer()  # first: operators watch the start-up (demo build progress) in it
        try:
            rd.set("loading", "loading maps from the database")
            ok, failed = self.store.load_all()
            self.load_failures = failed
            preset = self.settings.demo_preset
            if ok == 0 and not failed and preset != "none" and not self.store.has_any_level():
                # Replicas starting together on one database: one builds, the others wait and load.
                with exclusive(self.db, "demo", on_wait=lambda: rd.set(
                        "waiting_for_demo", "another replica is building the demo site; waiting to load it")):
                    if self.store.has_any_level():
                        ok, failed = self.store.load_all()
                        self.load_failures = failed
                        self._remember_demo_example(preset)  # the /docs example of the demo the other built
                    else:
                        rd.set("building_demo", f"building the simulated '{preset}' demo site (simulated "
                                                f"sensor); this can take minutes on first start")
                        self._import_demo(preset)
            elif preset != "none":
                self._remember_demo_example(preset)
            self._apply_torch_threads()
            rd.set("loading", "loading the text encoders of the loaded maps")
            self.warm_encoders()
            for site_id in sorted({e.site_id for e in self.registry.entries()}):
                self.engine.sites.current(site_id)  # cached now: queries never wait on the database for it
            if self.sync is not None:
                self.sync.start()
            rd.set("ready", f"{len(self.registry)} map(s) loaded" +
                   (f"; {len(failed)} failed to load" if failed else ""))
            self.metrics.ready.set(1)
        except Exception as e:  # noqa: BLE001 - reported through /readyz
            log.exception("start-up failed")
            rd.set("failed", f"start-up failed: {type(e).__name__}: {e}")
            return

    def _apply_torch_threads(self) -> None:
        from lamp_core.threads import ThreadChoice, apply_threads, available_cores

        import torch

        n = self.settings.resolved_torch_threads
        source = "default" if self.settings.torch_threads is None else "settings"
        if n <= 0:
            choice = ThreadChoice(torch.get_num_threads(), "torch-default", "serve", available_cores())
        else:
            self._torch_threads_before = torch.get_num_threads()
            choice = ThreadChoice(n, source, "serve", available_cores())
        self.torch_threads = apply_threads(choice).to_dict()

    def warm_encoders(self) -> None:
        """Load each map's text encoder and run one query per map now, so the first client
        query does not pay for model loading and first-call set-up."""
        for entry in self.registry.entries():
            m = entry.map
            try:
                z = self.engine.embed_text(m.encoder_id, "warm-up")
            except Exception as e:  # noqa: BLE001 - queries on that map will report ENCODER_UNAVAILABLE
                log.warning("encoder %s of %s/%s unavailable: %s", m.encoder_id, entry.site_id,
                            entry.level_name, e)
                continue
            try:
                m.query(z, m.graph.poses[0], top_k=1)
            except Exception as e:  # noqa: BLE001 - e.g. NO_VALID_ROUTE is irrelevant here
                log.debug("warm-up query on %s/%s: %s", entry.site_id, entry.level_name, e)
        # levels not loaded yet (LAMP_MAP_MEMORY_MB): their encoders, so a cold query pays the map only
        for enc in sorted({(ev.summary or {}).get("encoder") for ev in self.registry.evicted().values()} - {None}):
            try:
                self.engine.embed_text(str(enc), "warm-up")
            except Exception as e:  # noqa: BLE001 - reported by the queries on those levels
                log.warning("encoder %s unavailable: %s", enc, e)

    def _import_demo(self, preset: str) -> None:
        from .demo import build_demo

        demo = build_demo(self.settings.resolved_data_dir, preset, self.settings.demo_seed,
                          device=self.settings.device, on_stage=self.readiness.set_progress)
        for b in demo.bundles:
            self.store.import_bundle(b, mode="replace", site_id=_meta(b)["site"], level_name=_meta(b)["level"])
        if demo.site_file is not None:  # a multi-level demo (building): its lift and stairs
            self.engine.sites.import_text(demo.site_id, demo.site_file.read_bytes(), str(demo.site_file))
        self.demo_example = demo.example or None

    def _remember_demo_example(self, preset: str) -> None:
        from .demo import demo_cache_dir, load_cached

        demo = load_cached(demo_cache_dir(self.settings.resolved_data_dir, preset, self.settings.demo_seed))
        if demo is not None and demo.example and self.registry.has_site(demo.site_id):
            self.demo_example = demo.example

    def _start_viewer(self) -> None:
        if not self.settings.viewer:
            return
        try:
            from web.viewer import start_viewer  # the viewer is optional (web/ may be absent)
        except Exception as e:  # noqa: BLE001
            self.viewer_error = f"viewer unavailable: {type(e).__name__}: {e}"
            log.warning("%s; serving the API only", self.viewer_error)
            return
        try:
            from web.config import ViewerConfig

            from .security import viewer_access

            self.viewer = start_viewer(self.backend, self.settings.host, self.settings.viewer_port,
                                       config=ViewerConfig(live_keep=self.settings.viewer_live_keep,
                                                          access=viewer_access(self.settings)))
        except Exception as e:  # noqa: BLE001
            self.viewer_error = f"viewer failed to start: {type(e).__name__}: {e}"
            log.warning("%s; serving the API only", self.viewer_error)
            return
        log.info("viewer at %s", getattr(self.viewer, "url", f"port {self.settings.viewer_port}"))
        refresh = getattr(self.viewer, "refresh_sites", None)
        if callable(refresh):
            self.registry.on_change(lambda *_: _safe(refresh))

    def apply_update(self, site_id: str, level_name: str, capture_dir: Path, work: Path, cfg=None):
        """Update the served map of ``site_id``/``level_name`` with the drive at ``capture_dir``
        (:func:`lamp_core.update.update_map`, written under ``work``) and import the result as the
        level's next version: verified, versioned and hot-swapped as an import is. A refused update
        (``UPDATE_*``, ``BAD_CAPTURE``) leaves the current version serving. Updates of one level run
        one at a time; one that finds the level changed under it (another replica) is refused."""
        from lamp_core.capture import read_capture
        from lamp_core.update import update_map

        try:
            entry = self.registry.get(site_id, level_name)
        except Exception:  # noqa: BLE001 - unknown, or imported but not loadable
            raise ApiError("UNKNOWN_MAP", f"no loaded map for {site_id}/{level_name}: import its bundle first, "
                                          f"then update it") from None
        with self._update_lock(site_id, level_name):
            entry = self.registry.get(site_id, level_name)
            capture = read_capture(capture_dir)
            out, _ = update_map(entry.bundle_path, capture, work / "bundle", cfg, parent_version=entry.version,
                                device=self.settings.device)
            now = self.registry.get(site_id, level_name)
            if now.version != entry.version:
                raise ApiError("MAP_CHANGED", f"{site_id}/{level_name} changed from version {entry.version} to "
                                              f"{now.version} while the update ran; send the update again")
            return self.store.import_bundle(out, mode="replace", site_id=site_id, level_name=level_name)

    def _update_lock(self, site_id: str, level_name: str) -> threading.Lock:
        with _UPDATE_LOCKS_GUARD:
            return _UPDATE_LOCKS.setdefault((id(self), site_id, level_name), threading.Lock())

    def viewer_url(self, request_host: str | None = None) -> str | None:
        if self.viewer is None:
            return None
        port = getattr(self.viewer, "port", self.settings.viewer_port)
        host = request_host or "127.0.0.1"
        return f"http://{host}:{port}/"

    def shutdown(self) -> None:
        if self.settings.worker_slot is not None:
            slots.remove_marker(self.settings.resolved_data_dir / "workers", self.settings.worker_slot)
        if self.viewer is not None:
            try:
                self.viewer.stop()
            except Exception:  # noqa: BLE001
                log.exception("viewer did not stop cleanly")
        self.engine.feed.stop()
        self.registry.close()
        if self.engine.batcher is not None:
            self.engine.batcher.stop()
        if self.sync is not None:
            self.sync.stop()
        self.db.dispose()
        if self._torch_threads_before is not None:  # process-global: restore it
            import torch

            torch.set_num_threads(self._torch_threads_before)


_UPDATE_LOCKS: dict[tuple[int, str, str], threading.Lock] = {}
_UPDATE_LOCKS_GUARD = threading.Lock()


def _meta(bundle) -> dict:
    from lamp_core.bundle import read_meta

    return read_meta(bundle)


def _safe(fn) -> None:
    try:
        fn()
    except Exception:  # noqa: BLE001
        log.exception("viewer refresh failed")
