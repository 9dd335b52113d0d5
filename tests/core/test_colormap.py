"""The viridis table shared by the service's PNG heatmaps and the viewer."""

from __future__ import annotations

import numpy as np

from lamp_core.colormap import VIRIDIS_LUT, viridis


def test_viridis_table():
    lut = VIRIDIS_LUT
    assert lut.shape == (256, 3) and lut.dtype == np.uint8
    assert tuple(lut[0]) == (68, 1, 84) and tuple(lut[-1]) == (253, 231, 37)
    # Perceptually ordered: luminance increases monotonically along viridis.
    lum = lut @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(lum) > -1.0)
    assert np.all(np.diff(lut[:, 1].astype(int)) >= 0)  # green rises: the map can be inverted


def test_viridis_maps_range_and_non_finite():
    v = viridis(np.array([0.0, 0.5, 1.0, np.nan]), 0.0, 1.0)
    assert tuple(v[0]) == tuple(VIRIDIS_LUT[0]) and tuple(v[2]) == tuple(VIRIDIS_LUT[-1])
    assert tuple(v[3]) == tuple(VIRIDIS_LUT[0])
    assert tuple(viridis(np.array([5.0]), 0.0, 1.0)[0]) == tuple(VIRIDIS_LUT[-1])  # clipped
