import numpy as np
import pytest

from lamp_core.ros import simplify_polyline, via_points


def rdp_recursive(points, tol):
    """Ramer–Douglas–Peucker as written in every textbook: one span at a time (the reference)."""
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    keep = {0, len(xy) - 1}

    def split(a, b):
        if b <= a + 1:
            return
        s = xy[b] - xy[a]
        r = xy[a + 1:b] - xy[a]
        L2 = s @ s
        if L2 < 1e-18:
            d = np.hypot(r[:, 0], r[:, 1])
        else:
            t = np.clip((r[:, 0] * s[0] + r[:, 1] * s[1]) / L2, 0.0, 1.0)
            d = np.hypot(r[:, 0] - t * s[0], r[:, 1] - t * s[1])
        i = int(np.argmax(d))
        if d[i] > tol:
            keep.add(a + 1 + i)
            split(a, a + 1 + i)
            split(a + 1 + i, b)

    split(0, len(xy) - 1)
    return np.array(sorted(keep))


@pytest.mark.parametrize("seed", range(8))
def test_simplify_keeps_the_recursive_algorithms_vertices(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 800))
    pts = np.cumsum(rng.normal(size=(n, 3)) * [1.0, 1.0, 0.0], 0)
    if seed % 2:  # long straight runs with repeats and exact ties, as on driven roads
        pts = np.repeat(pts[:: 10], 3, axis=0)[:n]
    for tol in (0.0, 0.05, 0.5, 3.0):
        np.testing.assert_array_equal(simplify_polyline(pts, tol), rdp_recursive(pts, tol))


def test_simplify_small_and_degenerate_inputs():
    assert simplify_polyline(np.zeros((0, 3)), 0.1).tolist() == []
    assert simplify_polyline(np.zeros((2, 3)), 0.1).tolist() == [0, 1]
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0.0]])  # closed: chord of length 0
    assert simplify_polyline(square, 0.1).tolist() == rdp_recursive(square, 0.1).tolist()
    with pytest.raises(ValueError, match="finite"):
        simplify_polyline(np.array([[0, 0, 0], [np.nan, 1, 0], [2, 0, 0.0]]), 0.1)


def test_via_points_stay_within_spacing():
    pts = np.array([[0, 0, 0], [10, 0, 0], [10, 7, 0.0]])
    v = via_points(pts, 2.0)
    assert np.allclose(v[-1], pts[-1])
    gaps = np.linalg.norm(np.diff(np.concatenate([pts[:1], v])[:, :2], axis=0), axis=1)
    assert gaps.max() <= 2.0 + 1e-9
