"""The viridis colour map shared by the service's PNG heatmaps and the viewer (neither
needs the other): matplotlib's viridis sampled at 11 stops (0, 0.1, ..., 1) and
interpolated linearly in RGB into a 256-entry table. Its green channel rises strictly with
the value, so the mapping is monotone and can be inverted."""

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
