"""A database outage (issue 26): queries on loaded maps keep answering from memory, what needs the
database answers 503 ``DATABASE_UNAVAILABLE`` with ``Retry-After``, and the site-file cache never
makes a query wait on (or fail with) the database. The two-replica PostgreSQL rehearsal is
``tests/app/test_rehearsal_pg_restart.py``."""

from __future__ import annotations

import time

import pytest
from sqlalchemy.exc import OperationalError

from app.errors import ApiError
from app.site_plans import SitePlans


def _refused(*_a, **_k):
    raise OperationalError("SELECT 1", {}, ConnectionRefusedError("connection refused"))


class _Sessions:
    """A session factory that works until ``down`` is set, then fails like a stopped server."""

    def __init__(self, real) -> None:
        self.real, self.down, self.calls = real, False, 0

    def __call__(self):
        self.calls += 1
        if self.down:
            _refused()
        return self.real()


@pytest.fixture
def outage(fresh_tiny_client):
    """``(client, sessions)``: the private tiny app with every database session going through
    ``sessions`` (set ``sessions.down = True`` to cut the database)."""
    services = fresh_tiny_client.app.state.services
    sessions = _Sessions(services.sessions)
    services.sessions = services.store.sessions = services.engine.sites.sessions = sessions
    services.engine.sites.refresh_s = 0.0  # every query finds its site plan expired
    return fresh_tiny_client, sessions


def test_queries_answer_and_writes_get_503_while_the_database_is_away(outage, tiny_query, auth, problem, clone,
                                                                     tmp_path):
    client, sessions = outage
    assert client.post("/v1/query", json=tiny_query).status_code == 200
    sessions.down = True
    for _ in range(3):
        r = client.post("/v1/query", json=tiny_query)
        assert r.status_code == 200, r.text
    r = client.get("/v1/sites")
    body = problem(r, 503, "DATABASE_UNAVAILABLE")
    assert r.headers["retry-after"] == "5"
    assert "connection refused" not in body["detail"]  # the driver's message is logged, not sent
    entry = client.app.state.services.registry.get(tiny_query["site_id"], tiny_query["start"]["level_name"])
    src = clone(entry.bundle_path, client.app.state.services.store.data_dir / "in" / "v2", meta={"note": "v2"})
    r = client.put(f"/v1/admin/maps/{entry.site_id}/{entry.level_name}", json={"path": str(src)}, headers=auth)
    problem(r, 503, "DATABASE_UNAVAILABLE")
    assert r.headers["retry-after"] == "5"
    assert not (client.app.state.services.store.maps_dir / entry.site_id / entry.level_name /
                f"v{entry.version + 1}").exists()  # no half-written copy left behind
    sessions.down = False
    r = client.put(f"/v1/admin/maps/{entry.site_id}/{entry.level_name}", json={"path": str(src)}, headers=auth)
    assert r.status_code == 200 and r.json()["version"] == entry.version + 1, r.text
    assert client.post("/v1/query", json=tiny_query).json()["map_version"] == entry.version + 1


def test_site_plan_cache_answers_from_memory_and_refreshes_in_the_background(tiny_client):
    services = tiny_client.app.state.services
    sessions = _Sessions(services.sessions)
    plans = SitePlans(sessions, services.registry, refresh_s=0.05)
    site_id = services.registry.entries()[0].site_id
    assert plans.current(site_id) is None  # no site file: read once, cached
    sessions.down = True
    time.sleep(0.1)
    calls = sessions.calls
    for _ in range(20):
        assert plans.current(site_id) is None  # expired, served from the cache
    deadline = time.monotonic() + 5
    while plans.refresh_errors == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert plans.refresh_errors >= 1
    assert sessions.calls - calls <= 2  # one background re-read, not one per query
    with pytest.raises(ApiError) as e:
        plans.current("a-site-never-seen")
    assert e.value.code == "DATABASE_UNAVAILABLE" and e.value.status_code == 503
    assert e.value.headers == {"Retry-After": "5"}
