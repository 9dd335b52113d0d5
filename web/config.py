"""Viewer settings."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from lamp_core.config import require, require_positive


HEATMAP_MASKS = ("free_or_visited", "visited", "all")


@dataclass(frozen=True)
class ViewerConfig:
    """How the viewer draws. Sizes left at ``None`` scale with the level's extent."""

    top_k: int = 5
    """Candidate goals asked for with each query (``options.top_k``)."""
    access: Callable[[str, Mapping[str, str]], bool] | None = None
    """Who may open the viewer: called with the path and headers of each browser's websocket
    handshake (its cookies); False: the browser gets a notice and nothing of the maps. None:
    everyone (the service passes its read-key check when ``LAMP_READ_KEYS`` is set)."""
    live_keep: int = 50
    """Live fleet queries kept, listed and drawn (newest first); shared by every browser."""
    live_routes: int = 5
    """Newest live queries drawn with their route (older ones: goal marker only)."""
    live_on_start: bool = True
    """Subscribe to live queries when the viewer starts."""
    heatmap_on_query: bool = True
    """Ask the backend for a similarity heatmap after each query."""
    heatmap_max_cells: int = 40_000
    """Most heatmap cells drawn; the resolution is coarsened to stay below."""
    heatmap_max_image_side: int = 1024
    """Longest side (px) of the heatmap image after ``np.repeat`` upsampling."""
    heatmap_max_upsample: int = 8
    """Largest ``np.repeat`` factor per heatmap cell."""
    heatmap_resolution_m: float | None = None
    """Initial heatmap cell size (m); None: level extent / 64 (a 64-cell-wide grid)."""
    heatmap_mask: str = "free_or_visited"
    """Where the heatmap is drawn: ``free_or_visited`` (free cells of the floor plan, or
    within ``heatmap_visit_radius_m`` of a visited position), ``visited`` (near visited
    positions only) or ``all`` (the whole bounding box: mostly extrapolation)."""
    heatmap_visit_radius_m: float | None = None
    """Distance (m) from visited positions the heatmap reaches; None: extent / 40, at least 2 m."""
    heatmap_opacity: float = 0.8
    """Initial heatmap opacity in (0, 1]."""
    floorplan_max_side: int = 2048
    """Longest side (px) of the floor-plan texture; larger plans are block-downsampled."""
    label_candidates: bool = False
    """Label candidates with rank and score (default: numbers only; details on click)."""
    max_edge_segments: int = 300_000
    """Above this many polyline segments, edges are drawn straight (one segment each)."""
    point_size: float | None = None
    """Sampled-node point size (m); None: half the mean node spacing, clipped to
    [extent / 500, extent / 80]."""
    frustum_scale: float | None = None
    """Start/goal frustum size (m); None: level extent / 40, clipped to [0.3, 8]."""
    start_yaw_deg: float = 0.0
    """Initial heading of the start pose (deg, counter-clockwise from +x)."""
    title: str = "LAMP viewer"
    """Shown at the top of the GUI panel."""

    def __post_init__(self) -> None:
        for f in ("top_k", "live_keep", "live_routes", "floorplan_max_side", "heatmap_max_cells", "heatmap_max_image_side",
                  "heatmap_max_upsample", "max_edge_segments"):
            v = getattr(self, f)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, "ViewerConfig", f, v,
                    "must be an integer >= 1")
        require(self.heatmap_mask in HEATMAP_MASKS, "ViewerConfig", "heatmap_mask", self.heatmap_mask,
                f"must be one of {HEATMAP_MASKS}")
        require(isinstance(self.heatmap_opacity, (int, float)) and 0.0 < self.heatmap_opacity <= 1.0,
                "ViewerConfig", "heatmap_opacity", self.heatmap_opacity, "must be in (0, 1]")
        for f in ("heatmap_resolution_m", "heatmap_visit_radius_m", "point_size", "frustum_scale"):
            if getattr(self, f) is not None:
                require_positive(self, f)
        require(isinstance(self.start_yaw_deg, (int, float)) and math.isfinite(self.start_yaw_deg),
                "ViewerConfig", "start_yaw_deg", self.start_yaw_deg, "must be a finite number")
