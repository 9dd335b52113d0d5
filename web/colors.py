"""Colour maps for the viewer: viridis for similarities, a palette for live queries.

The viridis table is ``lamp_core.colormap``'s (shared with the service's PNG heatmaps):
its green channel rises strictly with the value, so the mapping is monotone and can be
inverted (``viridis_scalar``).
"""

from __future__ import annotations

import numpy as np

from lamp_core.colormap import VIRIDIS_LUT, viridis  # noqa: F401 - the one viridis table (PNG heatmaps too)

NODE_COLOR = (128, 134, 150)
"""Sampled nodes before any query (slate grey)."""
TRAVERSAL_COLOR = (200, 200, 200)
"""Points of the full traversal (light grey)."""
EDGE_COLOR = (95, 95, 95)
"""Traversed edges between sampled nodes."""
COARSE_PATH_COLOR = (255, 110, 0)
"""The viewer's own query: coarse path (orange)."""
FINE_PATH_COLOR = (230, 0, 126)
"""The viewer's own query: fine path (magenta)."""
START_COLOR = (20, 60, 230)
"""Start pose frustum (blue)."""
GOAL_COLOR = (220, 20, 60)
"""Refined goal pose frustum (crimson)."""
CANDIDATE_COLOR = (60, 60, 60)
"""Top-k candidate goal frustums."""
LIVE_PALETTE = (
    (0, 190, 255),   # sky blue
    (150, 60, 255),  # violet
    (255, 60, 60),   # red
    (140, 80, 20),   # brown
    (30, 30, 30),    # near black
    (255, 0, 255),   # fuchsia
    (0, 120, 120),   # teal
    (120, 120, 0),   # olive
)
"""Distinct colours of live queries, newest first; repeats past its length."""


def live_color(i: int) -> tuple[int, int, int]:
    return LIVE_PALETTE[i % len(LIVE_PALETTE)]


def value_range(*arrays: np.ndarray | None) -> tuple[float, float]:
    """``(min, max)`` over the finite entries of all given arrays; a flat range is widened."""
    finite = [np.asarray(a, dtype=np.float64).ravel() for a in arrays if a is not None]
    finite = [a[np.isfinite(a)] for a in finite]
    finite = [a for a in finite if a.size]
    if not finite:
        return 0.0, 1.0
    lo = float(min(a.min() for a in finite))
    hi = float(max(a.max() for a in finite))
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5e-3, hi + 0.5e-3
    return lo, hi


def viridis_rgba(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Like ``viridis`` but ``[..., 4]`` with alpha 0 where ``values`` is not finite."""
    v = np.asarray(values, dtype=np.float64)
    rgb = viridis(v, vmin, vmax)
    alpha = np.where(np.isfinite(v), 255, 0).astype(np.uint8)[..., None]
    return np.concatenate([rgb, alpha], -1)


def viridis_scalar(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert viridis: for colours ``[..., 3]`` return ``(t [...] in [0, 1], distance [...])``,
    ``distance`` being the RGB distance to the nearest table entry (small = viridis-like)."""
    c = np.asarray(rgb, dtype=np.float64)[..., :3]
    flat = c.reshape(-1, 1, 3)
    d = np.linalg.norm(flat - VIRIDIS_LUT[None].astype(np.float64), axis=-1)  # [P, 256]
    i = d.argmin(1)
    shape = c.shape[:-1]
    return (i / (len(VIRIDIS_LUT) - 1)).reshape(shape), d[np.arange(len(i)), i].reshape(shape)


def colorbar(width: int = 256, height: int = 16) -> np.ndarray:
    """A horizontal viridis bar ``[height, width, 3]`` uint8 (low on the left)."""
    row = viridis(np.linspace(0.0, 1.0, width), 0.0, 1.0)  # [W, 3]
    return np.repeat(row[None], height, 0)


def heatmap_image(sims: np.ndarray, vmin: float, vmax: float, upsample: int) -> np.ndarray:
    """``sims [H, W]`` -> RGBA image ``[H*u, W*u, 4]`` (cells repeated ``u`` times, crisp edges;
    non-finite cells transparent). Row ``i`` of ``sims`` stays row block ``i`` of the image."""
    u = int(upsample)
    if u < 1:
        raise ValueError(f"upsample must be >= 1, got {upsample}")
    img = viridis_rgba(sims, vmin, vmax)  # [H, W, 4]
    if u > 1:
        img = np.repeat(np.repeat(img, u, axis=0), u, axis=1)
    return img

FLOOR_FREE_COLOR = (236, 236, 230)
"""Free cells of the floor plan (off-white)."""
FLOOR_OCCUPIED_COLOR = (112, 116, 128)
"""Occupied cells of the floor plan (buildings, walls: slate)."""
FLOOR_UNKNOWN_COLOR = (243, 243, 241)
"""Unknown cells of the floor plan (and around the traversed area): light grey. The plane is
opaque, so the (partly transparent) heatmap above it always blends with it."""
TRAVERSED_AREA_COLOR = (222, 226, 236)
"""The traversed area, drawn when a level has no floor plan (pale blue-grey)."""
SELECTED_COLOR = (255, 196, 0)
"""A selected candidate or live query (amber)."""


def client_color(client_id: str | None, fallback_index: int = 0) -> tuple[int, int, int]:
    """A stable colour per robot/client id (the same robot keeps its colour); without an
    id, the palette entry ``fallback_index``."""
    if not client_id:
        return live_color(fallback_index)
    import zlib

    return live_color(zlib.crc32(str(client_id).encode()))
