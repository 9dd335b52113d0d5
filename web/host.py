"""What a browser's views share: its scene layers, and what each view may read or call of the
session that holds it (:class:`SessionHost`) and of the viewer (:class:`ViewerHost`).

``ClientSession`` (``session.py``) is the host: it owns the site and level shown, the scene
frame, the camera and the status line, builds the views (``query_view``, ``heatmap_view``,
``fleet_view``) and wires them together. The views import this module, never the session
or the viewer, so the arrows run one way: viewer -> session -> views -> panels -> actions.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from .layers import FloorLayer, HeatmapLayer, LevelLayer, LiveLayer, QueryLayer, SceneFrame
from .site_layer import SiteLayer

if TYPE_CHECKING:  # pragma: no cover
    from .config import ViewerConfig
    from .live import LiveFleet
    from .panels import StatusPanel


class Layers:
    """The scene layers of one browser (``layers.py``)."""

    def __init__(self, scene) -> None:
        self.floor = FloorLayer(scene)
        self.level = LevelLayer(scene)
        self.heatmap = HeatmapLayer(scene)
        self.query = QueryLayer(scene)
        self.live = LiveLayer(scene)
        self.site = SiteLayer(scene)

    def clear(self) -> None:
        for layer in (self.floor, self.level, self.heatmap, self.query, self.live, self.site):
            layer.clear()
        self.live.select(None, None)  # type: ignore[arg-type]


class ViewerHost(Protocol):
    """What a session reads of its ``LampViewer``."""

    backend: Any
    config: ViewerConfig
    live: LiveFleet
    """The fleet feed shared by every browser."""

    def set_live(self, enabled: bool) -> None: ...

    def progress_info(self) -> tuple[str | None, float | None, str]: ...


class SessionHost(Protocol):
    """What a view reads of (and asks from) the browser session that holds it."""

    viewer: ViewerHost
    client: Any
    backend: Any
    config: ViewerConfig
    lock: threading.RLock
    syncing: bool
    """Set while the session itself changes control values (their callbacks then do nothing)."""
    status: StatusPanel
    layers: Layers
    sites: list[dict]
    site_id: str | None
    level: str | None
    lamp_map: Any
    frame: SceneFrame
    start_plane_z: float
    visited_xy: np.ndarray | None

    @property
    def last_text(self) -> str | None: ...

    @property
    def last_response(self) -> dict | None: ...

    def guarded(self, event: Any, fn: Callable, *args, **kwargs) -> Any: ...

    def sync(self, fn: Callable[[], None]) -> None: ...

    def levels(self, site_id: str | None) -> list[str]: ...

    def select(self, site_id: str, level: str) -> None: ...

    def move_camera(self, points_scene: np.ndarray, *, top_down: bool = False) -> tuple[np.ndarray, np.ndarray]: ...

    def visit_radius(self) -> float: ...

    def run_query(self, text: str, *, top_k: int | None = None, heatmap: bool | None = None) -> dict: ...

    def update_heatmap(self, height: float | None = None, resolution: float | None = None) -> Any: ...
