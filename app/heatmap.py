"""Heatmap rendering: cosine grids to viridis PNG (Pillow; ``lamp_core.colormap``, the viewer's table)."""

from __future__ import annotations

import io

import numpy as np

from lamp_core.colormap import viridis


def colorize(sims: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """``sims [H, W]`` -> ``[H, W, 3]`` uint8 with row 0 at the *largest* y (north up)."""
    s = np.asarray(sims, dtype=np.float64)
    lo = float(np.nanmin(s)) if vmin is None else vmin
    hi = float(np.nanmax(s)) if vmax is None else vmax
    return viridis(s, lo, hi)[::-1]


def png_bytes(sims: np.ndarray, *, scale: int = 1) -> bytes:
    from PIL import Image

    rgb = colorize(sims)
    img = Image.fromarray(np.ascontiguousarray(rgb))  # [H, W, 3] uint8 -> RGB
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()
