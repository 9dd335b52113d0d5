"""The service's implementation of ``web.backend.ViewerBackend`` (+ the optional extras).

The viewer calls these methods in-process; ``query`` runs the same :class:`QueryEngine`
code path as ``POST /v1/query`` and takes/returns the same JSON. ``subscribe`` delivers
every answered ``POST /v1/query`` (request, response) as dicts — the viewer's live mode.
Errors are raised as ``lamp_core.errors.QueryError`` carrying the API's ``code`` (the
viewer never imports ``app``).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from pydantic import ValidationError

from lamp_core.errors import QueryError

from .engine import QueryEngine
from .errors import PROBLEM_TYPES, ApiError, validation_errors
from .registry import MapRegistry
from .schemas import QueryRequest


def level_summary(entry) -> dict[str, Any]:
    m = entry.map
    lo, hi = m.bounds()
    return {
        "level_name": entry.level_name,
        "elevation_m": float(m.elevation),
        "bounds": {"min": {"x": float(lo[0]), "y": float(lo[1]), "z": float(lo[2])},
                   "max": {"x": float(hi[0]), "y": float(hi[1]), "z": float(hi[2])}},
        "node_count": int(len(m.graph.poses)),
        "edge_count": int(len(m.graph.edges)),
        "encoder": m.encoder_id,
        "embedding_dim": int(m.dim),
        "bundle_version": int(entry.version),
        "simulated": bool(m.simulated),
    }


class ServiceViewerBackend:
    """``ViewerBackend`` over the service's registry and query engine."""

    def __init__(self, registry: MapRegistry, engine: QueryEngine, readiness=None) -> None:
        self.registry = registry
        self.engine = engine
        self.readiness = readiness
        """The service's ``Readiness`` (start-up state and demo build progress), if any."""

    # ------------------------------------------------------------------ required
    def list_sites(self) -> list[dict]:
        """Served sites and levels; a level evicted under ``LAMP_MAP_MEMORY_MB`` is listed with
        ``resident: false`` (choosing it in the viewer loads it)."""
        sites: dict[str, list[dict]] = {}
        for entry in self.registry.entries():
            sites.setdefault(entry.site_id, []).append({**level_summary(entry), "resident": True})
        for (site_id, level_name), ev in self.registry.evicted().items():
            summary = dict(ev.summary or {"level_name": level_name, "elevation_m": 0.0, "simulated": False})
            sites.setdefault(site_id, []).append({**summary, "level_name": level_name,
                                                  "bundle_version": ev.version, "resident": False})
        return [{"site_id": s, "levels": sorted(lv, key=lambda x: (x.get("elevation_m", 0.0), x["level_name"])),
                 "simulated": any(x.get("simulated") for x in lv)} for s, lv in sorted(sites.items())]

    def get_map(self, site_id: str, level_name: str):
        """The level's map; an evicted one is loaded first (the viewer waits for it)."""
        return self.registry.get(site_id, level_name, wait=None).map

    def query(self, request: dict) -> dict:
        try:
            return self.engine.query(QueryRequest.model_validate(request))
        except ValidationError as e:
            errs = validation_errors([{**err, "loc": ("body", *err.get("loc", ()))} for err in e.errors()])
            detail = "; ".join(f"{x['pointer']}: {x['detail']}" for x in errs)
            types = {err.get("type") for err in e.errors()}  # one domain code (EMPTY_TEXT, ...) as HTTP gives it
            code = next(iter(types)) if len(types) == 1 and next(iter(types)) in PROBLEM_TYPES else "BAD_REQUEST"
            raise QueryError(f"invalid request: {detail}", code=code,
                             pointer=errs[0]["pointer"] if errs else None) from None
        except ApiError as e:
            ptr = e.errors[0]["pointer"] if e.errors else None
            raise QueryError(str(e.detail), code=e.code, pointer=ptr) from None

    def subscribe(self, callback: Callable[[dict, dict], None]) -> Callable[[], None]:
        return self.engine.feed.subscribe(callback)

    # ------------------------------------------------------------------ extras
    def node_similarities(self, site_id: str, level_name: str, text: str) -> np.ndarray:
        m = self.get_map(site_id, level_name)
        z = self._embed(m, text)
        return np.asarray(m.node_similarities(z), dtype=np.float32)  # [K]

    def heatmap(self, site_id: str, level_name: str, text: str, height: float | None, resolution: float):
        try:
            _, hm = self.engine.heatmap(site_id, level_name, text, height=height, resolution=resolution)
        except ApiError as e:
            raise QueryError(str(e.detail), code=e.code) from None
        return hm

    def progress(self) -> dict | None:
        """Start-up state and demo build progress (``/readyz``'s), polled by the viewer."""
        return None if self.readiness is None else self.readiness.report()

    def traversal_points(self, site_id: str, level_name: str) -> np.ndarray | None:
        t = getattr(self.get_map(site_id, level_name), "traversal", None)
        return None if t is None else np.asarray(t)

    def _embed(self, lamp_map, text: str) -> np.ndarray:
        try:
            return self.engine.embed_text(lamp_map.encoder_id, self.engine.check_text(text))
        except ApiError as e:
            raise QueryError(str(e.detail), code=e.code) from None
