"""Heatmap grids: cached field values against a fresh evaluation, memory caps, the cache."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from lamp_core.bundle import load_bundle, save_bundle
from lamp_core.errors import QueryError
from lamp_core.geometry import camera_quat_from_yaw, canonicalize_quat
from lamp_core.grid import FieldGrid, GridCache, GridConfig, grid_spec

META = {"site": "toy", "level": "L1", "elevation": 0.0, "encoder": "test:enc", "embedding_dim": 32}


@pytest.fixture
def toy_map(tmp_path, toy_field, toy_graph):
    return load_bundle(save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph))


def _unit(d: int, seed: int = 0) -> np.ndarray:
    z = np.random.default_rng(seed).normal(size=d).astype(np.float32)
    return z / np.linalg.norm(z)


def test_cached_grid_matches_fresh_field_evaluation(toy_map):
    """The oracle: the best cosine over headings, evaluated pose by pose with the field."""
    z = _unit(32)
    hm = toy_map.similarity_grid(z, resolution=1.5, headings=4)
    spec = toy_map.grid_spec(resolution=1.5, headings=4)
    best = np.full((spec.ny, spec.nx), -np.inf)
    for k in range(4):
        q = canonicalize_quat(camera_quat_from_yaw(k * np.pi / 2, spec.pitch))
        X, Y = np.meshgrid(spec.xs, spec.ys)
        P = np.concatenate([np.stack([X.ravel(), Y.ravel(), np.full(X.size, spec.height)], 1),
                            np.repeat(q[None], X.size, 0)], 1)
        mu, _ = toy_map.field.predict(P)
        best = np.maximum(best, (mu @ z).reshape(spec.ny, spec.nx))
    np.testing.assert_allclose(hm.sims, best, atol=1e-5)
    np.testing.assert_allclose(hm.xs, spec.xs) and np.testing.assert_allclose(hm.ys, spec.ys)
    # A second goal on the same grid reuses the cached field values.
    toy_map.similarity_grid(_unit(32, 1), resolution=1.5, headings=4)
    assert toy_map.grid_stats()["hits"] >= 1


def test_memory_cap_coarsens_the_grid():
    lo, hi = np.zeros(3), np.array([100.0, 50.0, 0.0])
    for cap in (1 << 16, 1 << 20, 1 << 24):
        s = grid_spec(lo, hi, resolution=0.5, max_cells=10**7, max_bytes=cap, dim=384, height=1.2, pitch=0.1,
                      headings=4)
        assert s.nbytes(384) <= cap and s.resolution >= 0.5
        assert s.xs[-1] + s.resolution / 2 >= 100.0 and s.ys[-1] + s.resolution / 2 >= 50.0  # covers the level
    s = grid_spec(lo, hi, resolution=0.5, max_cells=100, max_bytes=1 << 30, dim=384, height=1.2, pitch=0.1,
                  headings=4)
    assert s.cells <= 100


@pytest.mark.parametrize("kw", [{"resolution": 0.0}, {"resolution": float("nan")}, {"resolution": -1.0},
                                {"height": float("inf")}, {"height": float("nan")}])
def test_bad_grid_requests_are_query_errors(toy_map, kw):
    with pytest.raises(QueryError) as e:
        toy_map.similarity_grid(_unit(32), **kw)
    assert e.value.code == "BAD_HEATMAP"


def test_cache_keeps_its_budget_and_computes_once(toy_map):
    calls = []

    def compute(spec):
        calls.append(spec)
        return FieldGrid.evaluate(toy_map.field, spec)

    one = toy_map.grid_spec(resolution=2.0).nbytes(32)
    cache = GridCache(budget=int(2.5 * one))
    specs = [toy_map.grid_spec(resolution=2.0, height=h) for h in (1.0, 1.1, 1.2)]
    for s in specs:
        cache.get(s, compute)
    st = cache.stats()
    assert st["grids"] == 2 and st["bytes"] <= cache.budget  # the least recently used went
    cache.get(specs[2], compute)
    assert len(calls) == 3 and cache.stats()["hits"] == 1
    # Concurrent requests for one new grid evaluate it once.
    new = toy_map.grid_spec(resolution=2.0, height=2.0)
    threads = [threading.Thread(target=cache.get, args=(new, compute)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls.count(new) == 1


def test_grid_config_is_validated():
    with pytest.raises(Exception, match="cache_bytes"):
        GridConfig(max_bytes=100, cache_bytes=10)
