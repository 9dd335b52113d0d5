"""Prometheus metrics of the service (one registry per app, so tests can build many apps).

Names follow Prometheus conventions (base units, ``_seconds``, ``_total``). Labels are
bounded enumerations only: never query text, site ids chosen by clients, or robot ids.
"""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

STAGES = ("text_embed", "coarse", "fine", "total")
_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.stage_seconds = Histogram(
            "lamp_query_stage_seconds", "Time spent in each stage of a goal query.", ["stage"],
            buckets=_BUCKETS, registry=self.registry)
        self.queries_total = Counter(
            "lamp_queries_total", "Goal queries by outcome ('ok' or the lower-cased error code).",
            ["outcome"], registry=self.registry)
        self.maps_loaded = Gauge("lamp_maps_loaded", "Level maps loaded in memory.", registry=self.registry)
        self.heatmaps_total = Counter("lamp_heatmaps_total", "Heatmaps computed (cache misses).",
                                      registry=self.registry)
        self.imports_total = Counter("lamp_map_imports_total", "Admin map imports by outcome.", ["outcome"],
                                     registry=self.registry)
        self.leftovers_removed = Counter(
            "lamp_crash_leftovers_removed_total",
            "Leftovers of earlier crashes removed at start-up ('upload': data/tmp/upload-*, 'staging': "
            "staging or swapped-out directories and temp files).", ["kind"], registry=self.registry)
        self.leftover_bytes_removed = Counter(
            "lamp_crash_leftover_bytes_removed_total", "Bytes of the leftovers removed at start-up.",
            registry=self.registry)
        for kind in ("upload", "staging"):
            self.leftovers_removed.labels(kind=kind)
        self.unhandled_errors = Counter(
            "lamp_unhandled_errors_total", "Requests answered 500 INTERNAL: a bug (the log has the request id).",
            registry=self.registry)
        self.ready = Gauge("lamp_ready", "1 when the service is ready to answer queries.",
                           registry=self.registry)
        for s in STAGES:
            self.stage_seconds.labels(stage=s)
        self.queries_total.labels(outcome="ok")

    def observe_stages(self, timing_ms: dict[str, float]) -> None:
        for stage in STAGES:
            if stage in timing_ms:
                self.stage_seconds.labels(stage=stage).observe(max(float(timing_ms[stage]), 0.0) / 1e3)

    def outcome(self, code: str | None) -> None:
        label = "ok" if code is None else _outcome_label(code)
        self.queries_total.labels(outcome=label).inc()

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


def _outcome_label(code: str) -> str:
    from .errors import PROBLEM_TYPES

    return code.lower() if code in PROBLEM_TYPES else "error"
