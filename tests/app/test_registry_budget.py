"""Many sites under a memory budget (issue 24): ``LAMP_MAP_MEMORY_MB`` bounds the resident
levels, the least recently used are evicted, an evicted level loads on use (answered in the
request within ``LAMP_MAP_LOAD_WAIT_S``, else 503 MAP_LOADING with Retry-After), and hot swaps
and deletes keep their meaning for evicted levels."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from app.registry import LoadedMap, MapLoading, MapRegistry, UnknownSite


class FakeMap:
    def __init__(self, nbytes: int, elevation: float = 0.0) -> None:
        self.nbytes = nbytes
        self.elevation = elevation

    def resident_nbytes(self) -> int:
        return self.nbytes


def entry(site: str, version: int = 1, nbytes: int = 100) -> LoadedMap:
    return LoadedMap(site, "L1", version, f"sha-{site}-{version}", Path(f"/maps/{site}/v{version}"), FakeMap(nbytes))


def registry_with_loader(budget: int, wait: float = 5.0, delay: float = 0.0, versions=None):
    reg = MapRegistry(budget_bytes=budget, load_wait_s=wait)
    calls: list[str] = []
    versions = versions if versions is not None else {}

    def loader(site_id: str, level_name: str):
        calls.append(site_id)
        time.sleep(delay)
        e = entry(site_id, versions.get(site_id, 1))
        reg.install(e)
        return reg.peek(site_id, level_name)

    reg.loader = loader
    return reg, calls


def test_least_recently_used_levels_are_evicted_to_fit_the_budget():
    reg, calls = registry_with_loader(budget=250)
    for s in ("a", "b"):
        reg.install(entry(s))
    reg.get("a", "L1")  # a is now more recently used than b
    reg.install(entry("c"))  # 300 > 250: b (least recently used) goes
    assert [e.site_id for e in reg.entries()] == ["a", "c"]
    assert set(reg.evicted()) == {("b", "L1")}
    assert reg.resident_total() == 200 and reg.memory()["evictions"] == 1
    assert reg.known_version("b", "L1") == 1 and reg.has_site("b") and reg.level_names("b") == ["L1"]
    assert {(r["site_id"], r["resident"]) for r in reg.versions()} == {("a", True), ("b", False), ("c", True)}
    got = reg.get("b", "L1")  # loads b again; a is now the least recently used
    assert got.site_id == "b" and calls == ["b"]
    assert [e.site_id for e in reg.entries()] == ["b", "c"] and set(reg.evicted()) == {("a", "L1")}
    reg.close()


def test_an_evicted_map_is_freed_at_once():
    """Maps hold reference cycles: eviction collects them, so the memory goes with the level."""
    import weakref

    reg = MapRegistry(budget_bytes=150)
    first = entry("a")
    first.map.cycle = first.map  # as a field module and its planner refer to each other
    ref = weakref.ref(first.map)
    reg.install(first)
    del first
    reg.install(entry("b"))  # evicts a
    assert set(reg.evicted()) == {("a", "L1")} and ref() is None


def test_a_level_larger_than_the_budget_is_served_alone():
    reg, _ = registry_with_loader(budget=50)
    reg.install(entry("a"))
    reg.install(entry("b"))
    assert [e.site_id for e in reg.entries()] == ["b"] and set(reg.evicted()) == {("a", "L1")}
    reg.close()


def test_no_budget_keeps_everything_resident():
    reg = MapRegistry()
    for s in "abcdef":
        reg.install(entry(s, nbytes=10**9))
    assert len(reg) == 6 and not reg.evicted() and reg.memory()["budget_bytes"] is None


def test_a_slow_load_answers_503_with_retry_after_and_then_serves():
    reg, calls = registry_with_loader(budget=150, wait=0.05, delay=0.6)
    reg.install(entry("a"))
    reg.install(entry("b"))  # a evicted
    with pytest.raises(MapLoading) as err:
        reg.get("a", "L1")
    assert err.value.code == "MAP_LOADING" and err.value.retry_after >= 1
    with pytest.raises(MapLoading):  # a second request joins the same load
        reg.get("a", "L1")
    assert reg.get("a", "L1", wait=None).site_id == "a"  # the load went on meanwhile
    assert calls == ["a"] and reg.memory()["loading_refusals"] == 2
    assert reg.retry_after_s() in (1, 2)  # the last load slept 0.6 s, rounded up (2 when a loaded machine stretches it past 1 s)
    reg.close()


def test_concurrent_cold_requests_load_once():
    reg, calls = registry_with_loader(budget=150, wait=10.0, delay=0.3)
    reg.install(entry("a"))
    reg.install(entry("b"))
    out: list[str] = []
    threads = [threading.Thread(target=lambda: out.append(reg.get("a", "L1").site_id)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert out == ["a"] * 4 and calls == ["a"]
    reg.close()


def test_swaps_and_deletes_of_evicted_levels():
    reg, calls = registry_with_loader(budget=150, versions={"a": 2})
    reg.install(entry("a", 1))
    reg.install(entry("b", 1))  # a v1 evicted
    reg.install(entry("a", 2))  # a hot swap while evicted: v2 served, b evicted
    assert reg.peek("a", "L1").version == 2 and set(reg.evicted()) == {("b", "L1")}
    assert reg.install(entry("a", 1)).version == 2  # versions only move forward
    reg.register_evicted("b", "L1", 3, "sha-b-3", Path("/maps/b/v3"))  # a newer version seen by the sync
    assert reg.known_version("b", "L1") == 3
    reg.register_evicted("b", "L1", 2, "sha-b-2", Path("/maps/b/v2"))  # an older one is ignored
    assert reg.known_version("b", "L1") == 3
    reg.remove("b", "L1", version=3)  # deleted while evicted
    assert reg.known_version("b", "L1") is None and not reg.evicted()
    with pytest.raises(UnknownSite):
        reg.get("b", "L1")
    assert calls == []
    reg.close()


# ---------------------------------------------------------------------- through the service
def _clone_sites(client, tiny_bundle, clone, auth, root: Path, n: int) -> list[str]:
    data = client.app.state.services.settings.resolved_data_dir
    ids = []
    for i in range(n):
        site = f"site-{i:02d}"
        dst = clone(tiny_bundle, data / "incoming" / site, meta={"site": site})
        r = client.put(f"/v1/admin/maps/{site}/L1", json={"path": str(dst)}, headers=auth)
        assert r.status_code in (200, 201), r.text
        ids.append(site)
    return ids


@pytest.fixture
def budget_client(tiny_cache, tmp_path, served_app):
    made = []

    def make(**kw):
        c = served_app(tiny_cache, tmp_path / f"data{len(made)}", **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.__exit__(None, None, None)


def test_service_serves_more_levels_than_fit_and_reports_them(budget_client, tiny_bundle, clone, auth, tiny_query,
                                                              tmp_path):
    c = budget_client(map_memory_mb=1)  # far less than one tiny level: one level resident at a time
    sites = _clone_sites(c, tiny_bundle, clone, auth, tmp_path, 3)
    h = c.get("/healthz").json()["memory"]
    assert h["budget_bytes"] == 1 << 20 and len(h["resident"]) == 1 and h["resident"][0]["bytes"] > 0
    assert len(h["evicted"]) == 3  # the demo site and two clones
    listed = c.app.state.services.backend.list_sites()
    assert {lv["resident"] for s in listed for lv in s["levels"]} == {True, False}  # the viewer lists both
    for site in sites:  # each query loads its level within the request (LAMP_MAP_LOAD_WAIT_S default 10 s)
        r = c.post("/v1/query", json={**tiny_query, "site_id": site})
        assert r.status_code == 200, r.text
        assert c.get("/healthz").json()["memory"]["resident"][0]["site_id"] == site
    text = c.get("/metrics").text
    assert 'lamp_map_resident_bytes{level_name="L1",site_id="site-02"}' in text
    assert "lamp_map_memory_budget_bytes 1.048576e+06" in text
    assert c.get(f"/v1/sites/{sites[0]}").json()["levels"][0]["loaded"] is False  # listing never loads it


def test_service_answers_503_map_loading_when_the_load_takes_longer(budget_client, tiny_bundle, clone, auth,
                                                                     tiny_query, tmp_path, problem):
    c = budget_client(map_memory_mb=1, map_load_wait_s=0)
    sites = _clone_sites(c, tiny_bundle, clone, auth, tmp_path, 2)
    body = problem(c.post("/v1/query", json={**tiny_query, "site_id": sites[0]}), 503, "MAP_LOADING")
    assert "LAMP_MAP_MEMORY_MB" in body["detail"]
    r = None
    for _ in range(100):  # the load went on: the level answers once it is in
        r = c.post("/v1/query", json={**tiny_query, "site_id": sites[0]})
        if r.status_code == 200:
            break
        assert int(r.headers["Retry-After"]) >= 1
        time.sleep(0.2)
    assert r is not None and r.status_code == 200, r.text


def test_start_under_a_budget_registers_levels_without_loading_them(served_app, tiny_cache, tiny_bundle, clone,
                                                                    auth, tiny_query, tmp_path):
    c = served_app(tiny_cache, tmp_path / "data", map_memory_mb=1)
    try:
        sites = _clone_sites(c, tiny_bundle, clone, auth, tmp_path, 2)
        settings = c.app.state.services.settings
    finally:
        c.__exit__(None, None, None)
    from tests.app.conftest import start_client

    c2 = start_client(settings)  # restart on the same database
    try:
        mem = c2.get("/healthz").json()["memory"]
        assert len(mem["resident"]) == 1 and len(mem["evicted"]) == 2  # the budget filled, the rest known
        for site in sites:
            assert c2.post("/v1/query", json={**tiny_query, "site_id": site}).status_code == 200
    finally:
        c2.__exit__(None, None, None)


def test_each_level_counts_its_overhead_under_the_budget():
    """``level_overhead_bytes`` (LAMP_MAP_LEVEL_OVERHEAD_MB) is part of every resident level's bytes:
    two 100-byte maps with 60 bytes of overhead each do not fit a 300-byte budget."""
    reg = MapRegistry(budget_bytes=300, level_overhead_bytes=60)
    reg.install(entry("a"))
    reg.install(entry("b"))  # 160 + 160 > 300: a goes
    assert [e.site_id for e in reg.entries()] == ["b"] and set(reg.evicted()) == {("a", "L1")}
    mem = reg.memory()
    assert mem["resident_bytes"] == 160 and mem["level_overhead_bytes"] == 60
    assert mem["resident"][0]["bytes"] == 160
    plain = MapRegistry(budget_bytes=300)  # without overhead both fit
    plain.install(entry("a"))
    plain.install(entry("b"))
    assert len(plain.entries()) == 2
    reg.close()
    plain.close()


def test_room_is_made_before_an_evicted_level_loads_again():
    """A level evicted once is known by its bytes: before it loads again, least recently used levels
    go until it fits, so the resident bytes never pass the budget by a level during the load."""
    reg, calls = registry_with_loader(budget=250)
    seen: list[int] = []
    inner = reg.loader

    def loader(site_id, level_name):
        seen.append(reg.resident_total())  # what is resident while the level loads
        return inner(site_id, level_name)

    reg.loader = loader
    for s in ("a", "b", "c"):
        reg.install(entry(s))  # c evicts a (100 bytes)
    assert set(reg.evicted()) == {("a", "L1")} and reg.evicted()[("a", "L1")].nbytes == 100
    got = reg.get("a", "L1")
    assert got.site_id == "a" and seen == [100]  # b went before a loaded (200 + 100 > 250)
    assert {e.site_id for e in reg.entries()} == {"a", "c"} and reg.resident_total() == 200
    reg.close()
