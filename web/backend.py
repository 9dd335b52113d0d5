"""What the viewer needs from the service: the ``ViewerBackend`` protocol.

The viewer never imports ``app``. The service hands it an object with the four
required methods of ``ViewerBackend`` (docs/architecture.md, "Service ↔ viewer").
Three more methods are optional (``ViewerBackendExtras``); the viewer looks for each
with ``getattr`` and degrades gracefully without it. They exist so the viewer never
re-implements the method: similarities and heatmaps come from the service, which
simply calls ``LampMap.node_similarities`` / ``LampMap.similarity_grid`` with the
goal embedded by the map's encoder.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from lamp_core.lampmap import Heatmap, LampMap

QueryCallback = Callable[[dict, dict], None]
"""``callback(request, response)``: one answered ``POST /v1/query`` (JSON dicts, read-only)."""


@runtime_checkable
class ViewerBackend(Protocol):
    """Required interface (docs/architecture.md)."""

    def list_sites(self) -> list[dict]:
        """``[{"site_id": str, "levels": [{"level_name": str, ...}, ...]}, ...]``."""
        ...

    def get_map(self, site_id: str, level_name: str) -> "LampMap":
        """The loaded map of one level (``graph``, ``bounds()``, ``elevation``, ...)."""
        ...

    def query(self, request: dict) -> dict:
        """The same JSON in and out as ``POST /v1/query`` (and the same code path)."""
        ...

    def subscribe(self, callback: QueryCallback) -> Callable[[], None]:
        """Call ``callback(request, response)`` after every answered query; returns an
        unsubscribe function. Callbacks must not mutate the dicts they get."""
        ...


@runtime_checkable
class ViewerBackendExtras(Protocol):
    """Optional methods; each may be absent (checked one by one with ``getattr``)."""

    def node_similarities(self, site_id: str, level_name: str, text: str) -> np.ndarray:
        """Cosine similarity ``[K]`` of every sampled node (``graph.poses`` order) to the
        goal text embedded by the map's encoder (= ``LampMap.node_similarities(z)``)."""
        ...

    def heatmap(self, site_id: str, level_name: str, text: str, height: float | None,
                resolution: float) -> "Heatmap":
        """``LampMap.similarity_grid(z, height, resolution)``: ``xs [W]``, ``ys [H]`` cell
        centres (m, world), ``sims [H, W]``, ``height`` (world z, m), ``resolution`` (m)."""
        ...

    def traversal_points(self, site_id: str, level_name: str) -> np.ndarray | None:
        """Positions ``[T, 3]`` of the full traversal (display only) or ``None``."""
        ...


@runtime_checkable
class ViewerBackendProgress(Protocol):
    """Optional: the service's start-up progress, polled by the viewer until it is ready."""

    def progress(self) -> dict | None:
        """Start-up state ``{"state", "stage", "progress" (0-1 or None), "detail"}`` (what
        ``/readyz`` reports); the viewer shows it while the service builds its demo site."""
        ...


OPTIONAL_METHODS = ("node_similarities", "heatmap", "traversal_points", "progress")


def optional_method(backend: Any, name: str) -> Callable | None:
    """``backend.<name>`` if it is an optional method the backend implements, else None."""
    if name not in OPTIONAL_METHODS:
        raise ValueError(f"{name!r} is not an optional ViewerBackend method {OPTIONAL_METHODS}")
    fn = getattr(backend, name, None)
    return fn if callable(fn) else None


def check_backend(backend: Any) -> None:
    """Raise TypeError naming the missing required methods."""
    missing = [m for m in ("list_sites", "get_map", "query", "subscribe")
               if not callable(getattr(backend, m, None))]
    if missing:
        raise TypeError(f"{type(backend).__name__} is not a ViewerBackend: missing {missing}")
