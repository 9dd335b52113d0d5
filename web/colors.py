"""Colour maps for the viewer: viridis for similarities, a palette for live queries.

Viridis is matplotlib's, sampled at 11 stops (0, 0.1, ..., 1) and interpolated
linearly in RGB into a 256-entry table. Its green channel rises strictly with the
value, so the mapping is monotone and can be inverted (``viridis_scalar``).
"""

from __future__ import annotations

import numpy as np

_VIRIDIS_STOPS = np.array([
    [0x44, 0x01, 0x54], [0x48, 0x24, 0x75], [0x41, 0x44, 0x87], [0x35, 0x5F, 0x8D],
    [0x2A, 0x78, 0x8E], [0x21, 0x91, 0x8C], [0x22, 0xA8, 0x84], [0x44, 0xBF, 0x70],
    [0x7A, 0xD1, 0x51], [0xBD, 0xDF, 0x26], [0xFD, 0xE7, 0x25],
], dtype=np.float64)  # [11, 3]


def _build_lut(n: int = 256) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    s = np.linspace(0.0, 1.0, len(_VIRIDIS_STOPS))
    lut = np.stack([np.interp(t, s, _VIRIDIS_STOPS[:, c]) for c in range(3)], -1)
    return np.round(lut).astype(np.uint8)


VIRIDIS_LUT = _build_lut()
"""``[256, 3]`` uint8 viridis table."""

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


def viridis(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Map ``values [...]`` to uint8 RGB ``[..., 3]``; ``vmin`` -> dark purple, ``vmax`` -> yellow.

    Non-finite values map to the lowest colour (use ``viridis_rgba`` to make them transparent).
    """
    v = np.asarray(values, dtype=np.float64)
    span = max(float(vmax) - float(vmin), 1e-12)
    t = np.clip((v - vmin) / span, 0.0, 1.0)
    t = np.where(np.isfinite(t), t, 0.0)
    idx = np.round(t * (len(VIRIDIS_LUT) - 1)).astype(np.int64)
    return VIRIDIS_LUT[idx]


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
FLOOR_UNKNOWN_RGBA = (0, 0, 0, 0)
"""Unknown cells of the floor plan: not drawn."""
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
