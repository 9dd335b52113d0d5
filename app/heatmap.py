"""Heatmap rendering: cosine grids to viridis PNG (Pillow; matplotlib's colormap when installed)."""

from __future__ import annotations

import io

import numpy as np

# viridis at 0, 1/8, ..., 1 (matplotlib's values); interpolated linearly to 256 entries.
_VIRIDIS_ANCHORS = np.array([
    [68, 1, 84], [72, 40, 120], [62, 73, 137], [49, 104, 142], [38, 130, 142],
    [31, 158, 137], [53, 183, 121], [110, 206, 88], [253, 231, 37]], dtype=np.float64)


def viridis_lut() -> np.ndarray:
    """``[256, 3]`` uint8 viridis colours."""
    try:  # the exact colormap when matplotlib is around
        from matplotlib import colormaps  # type: ignore[import-not-found]

        return (colormaps["viridis"](np.linspace(0, 1, 256))[:, :3] * 255).round().astype(np.uint8)
    except Exception:  # noqa: BLE001 - matplotlib is optional
        pass
    x = np.linspace(0, 1, 256)
    xp = np.linspace(0, 1, len(_VIRIDIS_ANCHORS))
    lut = np.stack([np.interp(x, xp, _VIRIDIS_ANCHORS[:, c]) for c in range(3)], 1)
    return lut.round().astype(np.uint8)


_LUT = viridis_lut()


def colorize(sims: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """``sims [H, W]`` -> ``[H, W, 3]`` uint8 with row 0 at the *largest* y (north up)."""
    s = np.asarray(sims, dtype=np.float64)
    lo = float(np.nanmin(s)) if vmin is None else vmin
    hi = float(np.nanmax(s)) if vmax is None else vmax
    t = (s - lo) / (hi - lo) if hi > lo else np.zeros_like(s)
    idx = np.clip(np.nan_to_num(t) * 255, 0, 255).round().astype(np.int64)
    return _LUT[idx][::-1]


def png_bytes(sims: np.ndarray, *, scale: int = 1) -> bytes:
    from PIL import Image

    rgb = colorize(sims)
    img = Image.fromarray(np.ascontiguousarray(rgb))  # [H, W, 3] uint8 -> RGB
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()
