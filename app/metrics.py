"""Prometheus metrics of the service (one registry per app, so tests can build many apps).

Names follow Prometheus conventions (base units, ``_seconds``, ``_total``). Labels are
bounded enumerations only: never query text, site ids chosen by clients, or robot ids.

- **HTTP (RED)**: ``http_requests_total{method, route, status}`` and
  ``http_request_duration_seconds{method, route, status}`` by route *template*
  (``/v1/sites/{site_id}``; ``<unmatched>`` for paths no route serves), from
  :class:`HttpMetricsMiddleware`, the outermost middleware (so 413s, CORS preflights and
  the drain's 503s are counted too).
- **Queries**: ``lamp_query_seconds`` (whole query) and ``lamp_query_stage_seconds{stage}``
  (``text_embed``, ``coarse``, ``fine``: disjoint parts, so a ``sum`` over stages never counts
  a query twice), ``lamp_queries_total{outcome}``.
- **Process**: ``process_*``, ``python_info`` and ``python_gc_*`` of prometheus-client's collectors;
  ``lamp_build_info{version, git_sha, torch}``.
- **Several workers** (``lamp serve --workers N``): prometheus-client's multiprocess mode.
  The supervisor points ``PROMETHEUS_MULTIPROC_DIR`` at a fresh directory before it spawns
  the workers (:func:`prepare_multiprocess_dir`); each worker writes its values there and a
  scrape of any worker reads every worker's files, so one scrape covers all of them: counters
  and histograms are summed (a dead worker's counts stay in the sums), gauges follow their
  ``multiprocess_mode`` (:data:`GAUGE_MODES`), and ``process_*`` is reported per live
  worker with a ``pid`` label.
"""

from __future__ import annotations

import glob
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from prometheus_client import (CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, GCCollector, Histogram,
                               PlatformCollector, ProcessCollector, generate_latest)

if TYPE_CHECKING:
    from starlette.types import ASGIApp, Message, Receive, Scope, Send

STAGES = ("text_embed", "coarse", "fine")
"""Disjoint stages of a query (``timing_ms`` keys); the whole query is ``lamp_query_seconds``."""
_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
UNMATCHED_ROUTE = "<unmatched>"
GAUGE_MODES = {"lamp_ready": "livemin", "lamp_maps_loaded": "livemin", "lamp_build_info": "livemax",
               "lamp_map_resident_bytes": "livesum", "lamp_map_memory_budget_bytes": "livemax"}
"""How several workers' gauges combine in one scrape (prometheus-client ``multiprocess_mode``):
``livemin`` of ``lamp_ready`` is 1 only when every live worker is ready, of ``lamp_maps_loaded``
the fewest maps any live worker holds. A gauge that each worker holds a share of (bytes
resident) is ``livesum``. ``live*`` modes drop a worker's value when it dies
(:func:`reap_dead_workers`)."""


def multiprocess_dir() -> str | None:
    """The multiprocess directory when this process runs in prometheus-client's multiprocess
    mode (the variable is read when ``prometheus_client`` is imported), else None."""
    return os.environ.get(MULTIPROC_ENV) or os.environ.get(MULTIPROC_ENV.lower()) or None


def prepare_multiprocess_dir() -> str:
    """Set up the directory for ``lamp serve --workers N`` before the workers are spawned: the
    operator's ``PROMETHEUS_MULTIPROC_DIR`` emptied of earlier runs' files, or a fresh temporary
    directory, exported so the workers inherit it. Returns the directory."""
    given = multiprocess_dir()
    if given:
        Path(given).mkdir(parents=True, exist_ok=True)
        for f in glob.glob(os.path.join(given, "*.db")):
            os.remove(f)  # values of an earlier run would be summed into this one's
        path = given
    else:
        path = tempfile.mkdtemp(prefix="lamp-metrics-")
        import atexit

        atexit.register(shutil.rmtree, path, True)
    os.environ[MULTIPROC_ENV] = path
    return path


_PID_RE = re.compile(r"_(\d+)\.db$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def worker_pids(path: str) -> list[int]:
    """Pids that wrote values into the multiprocess directory."""
    pids = {int(m.group(1)) for f in os.listdir(path) if (m := _PID_RE.search(f))}
    return sorted(pids)


def reap_dead_workers(path: str) -> list[int]:
    """Drop the live-mode gauge files of workers that are gone (uvicorn restarts a dead worker
    under a new pid, so nothing else would); returns the live pids."""
    from prometheus_client import multiprocess

    live = []
    for pid in worker_pids(path):
        if _alive(pid):
            live.append(pid)
        else:
            multiprocess.mark_process_dead(pid, path)
    return live


class WorkerProcessCollector:
    """``process_*`` of every live worker, each with a ``pid`` label (multiprocess mode)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def collect(self):
        families: dict[str, object] = {}
        for pid in reap_dead_workers(self.path):
            for fam in ProcessCollector(pid=lambda p=pid: p, registry=None).collect():
                into = families.setdefault(fam.name, _family_like(fam))
                for s in fam.samples:
                    into.add_sample(s.name, {**s.labels, "pid": str(pid)}, s.value)  # type: ignore[attr-defined]
        yield from families.values()


def _family_like(fam):
    from prometheus_client.metrics_core import Metric

    return Metric(fam.name, fam.documentation, fam.type, fam.unit)


def build_info() -> dict[str, str]:
    """``version`` (the installed distribution), ``git_sha`` (``LAMP_GIT_SHA``, which the image
    build sets, else the checkout's HEAD, else ``unknown``) and ``torch`` (its version, read
    from the installed metadata without importing it)."""
    from importlib.metadata import PackageNotFoundError, version

    def dist(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "unknown"

    sha = os.environ.get("LAMP_GIT_SHA", "").strip()
    root = Path(__file__).resolve().parents[1]
    if not sha and (root / ".git").exists():
        try:
            sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                 text=True, timeout=5).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            sha = ""
    return {"version": dist("lamp"), "git_sha": sha or "unknown", "torch": dist("torch")}


class Metrics:
    def __init__(self) -> None:
        self.multiprocess_dir = multiprocess_dir()
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.http_requests = Counter(
            "http_requests_total", "HTTP requests by method, route template and status.",
            ["method", "route", "status"], registry=r)
        self.http_duration = Histogram(
            "http_request_duration_seconds", "HTTP request duration (to the end of the response body) by method, "
            "route template and status.", ["method", "route", "status"], buckets=HTTP_BUCKETS, registry=r)
        self.query_seconds = Histogram(
            "lamp_query_seconds", "Time to answer a goal query (every stage).", buckets=_BUCKETS, registry=r)
        self.stage_seconds = Histogram(
            "lamp_query_stage_seconds", "Time spent in each stage of a goal query (disjoint stages: "
            "text_embed, coarse, fine; lamp_query_seconds is the whole).", ["stage"], buckets=_BUCKETS, registry=r)
        self.queries_total = Counter(
            "lamp_queries_total", "Goal queries by outcome ('ok' or the lower-cased error code).",
            ["outcome"], registry=r)
        self.maps_loaded = Gauge("lamp_maps_loaded", "Level maps loaded in memory.", registry=r,
                                 multiprocess_mode=GAUGE_MODES["lamp_maps_loaded"])
        self.map_resident_bytes = Gauge(
            "lamp_map_resident_bytes", "Bytes a level's map holds in memory (0: evicted under LAMP_MAP_MEMORY_MB, "
            "or not loaded); several workers: summed over the live ones.", ["site_id", "level_name"], registry=r,
            multiprocess_mode=GAUGE_MODES["lamp_map_resident_bytes"])
        self.map_memory_budget = Gauge(
            "lamp_map_memory_budget_bytes", "LAMP_MAP_MEMORY_MB in bytes, per process (0: unbounded).", registry=r,
            multiprocess_mode=GAUGE_MODES["lamp_map_memory_budget_bytes"])
        self.map_evictions = Counter("lamp_map_evictions_total", "Levels evicted from memory (LAMP_MAP_MEMORY_MB).",
                                     registry=r)
        self.map_loads_on_use = Counter("lamp_map_loads_on_use_total", "Evicted levels loaded again by a request.",
                                        registry=r)
        self.heatmaps_total = Counter("lamp_heatmaps_total", "Heatmaps computed (cache misses).", registry=r)
        self.imports_total = Counter("lamp_map_imports_total", "Admin map imports by outcome.", ["outcome"],
                                     registry=r)
        self.leftovers_removed = Counter(
            "lamp_crash_leftovers_removed_total",
            "Leftovers of earlier crashes removed at start-up ('upload': data/tmp/upload-*, 'staging': "
            "staging or swapped-out directories and temp files).", ["kind"], registry=r)
        self.leftover_bytes_removed = Counter(
            "lamp_crash_leftover_bytes_removed_total", "Bytes of the leftovers removed at start-up.", registry=r)
        for kind in ("upload", "staging"):
            self.leftovers_removed.labels(kind=kind)
        self.unhandled_errors = Counter(
            "lamp_unhandled_errors_total", "Requests answered 500 INTERNAL: a bug (the log has the request id).",
            registry=r)
        self.rate_limited = Counter(
            "lamp_rate_limited_total", "Queries refused 429 RATE_LIMITED (LAMP_QUERY_RATE_LIMIT).", registry=r)
        self.ready = Gauge("lamp_ready", "1 when the service is ready to answer queries.", registry=r,
                           multiprocess_mode=GAUGE_MODES["lamp_ready"])
        info = build_info()
        self.build_info = Gauge("lamp_build_info", "Build of the service: always 1, the build in the labels.",
                                list(info), registry=r, multiprocess_mode=GAUGE_MODES["lamp_build_info"])
        self.build_info.labels(**info).set(1)
        for s in STAGES:
            self.stage_seconds.labels(stage=s)
        self.queries_total.labels(outcome="ok")
        if self.multiprocess_dir is None:  # one process: its own collectors (multiprocess: at scrape)
            ProcessCollector(registry=r)
            PlatformCollector(registry=r)
            GCCollector(registry=r)

    def observe_stages(self, timing_ms: dict[str, float]) -> None:
        """A query's ``timing_ms``: each stage into its histogram, ``total`` into ``lamp_query_seconds``."""
        for stage in STAGES:
            if stage in timing_ms:
                self.stage_seconds.labels(stage=stage).observe(max(float(timing_ms[stage]), 0.0) / 1e3)
        if "total" in timing_ms:
            self.query_seconds.observe(max(float(timing_ms["total"]), 0.0) / 1e3)

    def outcome(self, code: str | None) -> None:
        label = "ok" if code is None else _outcome_label(code)
        self.queries_total.labels(outcome=label).inc()

    def observe_http(self, method: str, route: str, status: int, seconds: float) -> None:
        labels = {"method": method, "route": route, "status": str(status)}
        self.http_requests.labels(**labels).inc()
        self.http_duration.labels(**labels).observe(seconds)

    def render(self) -> tuple[bytes, str]:
        """The exposition: this process's registry, or, in multiprocess mode, every worker's values."""
        if self.multiprocess_dir is None:
            return generate_latest(self.registry), CONTENT_TYPE_LATEST
        from prometheus_client import multiprocess

        scrape = CollectorRegistry()
        multiprocess.MultiProcessCollector(scrape, path=self.multiprocess_dir)
        PlatformCollector(registry=scrape)
        scrape.register(WorkerProcessCollector(self.multiprocess_dir))
        return generate_latest(scrape), CONTENT_TYPE_LATEST


def _outcome_label(code: str) -> str:
    from .errors import PROBLEM_TYPES

    return code.lower() if code in PROBLEM_TYPES else "error"


def route_template(scope: Scope) -> str:
    """The path template of the route that served the request (bounded: one per route). A request
    answered before routing (413 of the body limit, the drain's 503, a CORS preflight) gets the
    template of the route its path matches; a path that no route serves, :data:`UNMATCHED_ROUTE`."""
    route = scope.get("route")
    if route is None:
        from starlette.routing import Match

        partial = None
        for r in _flat_routes(scope.get("app")):
            match, _ = r.matches(scope)
            if match == Match.FULL:
                route = r
                break
            if match == Match.PARTIAL and partial is None:
                partial = r
        route = route or partial
    path = getattr(route, "path", None)
    return path if isinstance(path, str) and path else UNMATCHED_ROUTE


def _flat_routes(app) -> list:
    """The app's routes with included routers flattened (FastAPI keeps an included router as one
    entry of ``app.routes``, holding its routes, prefix applied, in ``original_router``)."""
    state = getattr(app, "state", None)
    cached = getattr(state, "flat_routes", None) if state is not None else None
    if cached is not None:
        return cached

    def walk(routes):
        for r in routes:
            inner = getattr(r, "original_router", None)
            if inner is not None:
                yield from walk(inner.routes)
            else:
                yield r

    flat = list(walk(getattr(app, "routes", [])))
    if state is not None:
        state.flat_routes = flat
    return flat


class HttpMetricsMiddleware:
    """Counts every HTTP request and its duration by method, route template and status, into the
    metrics of the app's services (requests before the app's lifespan has run are not counted)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = [500]

        async def send_status(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message.get("status", 500))
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            services = getattr(getattr(scope.get("app"), "state", None), "services", None)
            if services is not None:
                method = scope.get("method", "GET")
                services.metrics.observe_http(method if method in _METHODS else "OTHER", route_template(scope),
                                              status[0], time.perf_counter() - t0)


_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
