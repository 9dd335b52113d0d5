"""Viewer settings."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lamp_core.config import require, require_positive


@dataclass(frozen=True)
class ViewerConfig:
    """How the viewer draws. Sizes left at ``None`` scale with the level's extent."""

    top_k: int = 5
    """Candidate goals asked for with each query (``options.top_k``)."""
    live_keep: int = 5
    """Live queries kept and drawn (newest first, distinct colours)."""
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
        for f in ("top_k", "live_keep", "heatmap_max_cells", "heatmap_max_image_side",
                  "heatmap_max_upsample", "max_edge_segments"):
            v = getattr(self, f)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, "ViewerConfig", f, v,
                    "must be an integer >= 1")
        for f in ("heatmap_resolution_m", "point_size", "frustum_scale"):
            if getattr(self, f) is not None:
                require_positive(self, f)
        require(isinstance(self.start_yaw_deg, (int, float)) and math.isfinite(self.start_yaw_deg),
                "ViewerConfig", "start_yaw_deg", self.start_yaw_deg, "must be a finite number")
