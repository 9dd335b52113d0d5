"""Heatmap limits: a memory cap per request and a concurrency limit answering 503."""

from __future__ import annotations

import threading

HEATMAP = "/v1/sites/sim-tiny/levels/L1/heatmap"


def test_memory_cap_per_request(served_app, tiny_cache, tmp_path):
    c = served_app(tiny_cache, tmp_path / "data", heatmap_max_bytes=1 << 18, heatmap_cache_bytes=1 << 20)
    try:
        d = c.get(HEATMAP, params={"text": "a bench", "resolution": 0.1}).json()
        m = c.app.state.services.registry.get("sim-tiny", "L1").map
        cells = len(d["xs"]) * len(d["ys"])
        assert cells * m.grid_config.headings * m.dim * 4 <= 1 << 18 and d["resolution_m"] > 0.1
        assert m.grid_stats()["bytes"] <= 1 << 20
    finally:
        c.__exit__(None, None, None)


def test_too_many_concurrent_heatmaps_get_503_with_retry_after(served_app, tiny_cache, tmp_path, problem):
    c = served_app(tiny_cache, tmp_path / "data", heatmap_concurrency=1)
    try:
        m = c.app.state.services.registry.get("sim-tiny", "L1").map
        entered, release = threading.Event(), threading.Event()
        real = m.similarity_grid

        def slow(*a, **kw):
            entered.set()
            release.wait(30)
            return real(*a, **kw)

        m.similarity_grid = slow
        first: list = []
        t = threading.Thread(target=lambda: first.append(c.get(HEATMAP, params={"text": "a bench"})))
        t.start()
        assert entered.wait(30)
        r = c.get(HEATMAP, params={"text": "a tree"})
        p = problem(r, 503, "HEATMAP_BUSY")
        assert r.headers["retry-after"] == "1" and "LAMP_HEATMAP_CONCURRENCY" in p["detail"]
        release.set()
        t.join(30)
        assert first[0].status_code == 200
        assert c.get(HEATMAP, params={"text": "a tree"}).status_code == 200  # the slot is free again
    finally:
        c.__exit__(None, None, None)


def test_bad_settings_named(make_settings):
    import pytest

    from app.settings import SettingsError

    with pytest.raises(SettingsError, match="LAMP_HEATMAP_CACHE_BYTES"):
        make_settings(heatmap_max_bytes=1 << 20, heatmap_cache_bytes=1 << 19)
