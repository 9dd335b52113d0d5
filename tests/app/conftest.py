"""Fixtures of the service tests.

The ``tiny`` simulated site is simulated and built ONCE per test session (the suite's
``tiny_site`` fixture; map builds cost CPU time) and laid out as the service's demo cache
(``<dir>/demo/tiny-seed0``); apps under test get a fresh data dir seeded with a copy of
that cache, so their start-up exercises the real demo path (import from cache) without
rebuilding.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

ADMIN_KEY = "test-admin-key-0123456789"
PG_URL = __import__("os").environ.get("LAMP_TEST_DATABASE_URL", "").strip()
"""Live PostgreSQL for tests marked ``postgres`` (read before ``_no_lamp_env`` clears LAMP_*)."""


def _env_clean(monkeypatch) -> None:
    import os

    for k in list(os.environ):
        if k.startswith("LAMP_"):
            monkeypatch.delenv(k, raising=False)


@pytest.fixture(autouse=True)
def _no_lamp_env(monkeypatch):
    """Tests never see the developer's LAMP_* variables."""
    _env_clean(monkeypatch)


@pytest.fixture
def make_settings(tmp_path):
    from app.settings import load_settings

    def make(**kw):
        kw.setdefault("data_dir", tmp_path / "data")
        kw.setdefault("demo_preset", "none")
        kw.setdefault("viewer", False)
        kw.setdefault("admin_keys", ADMIN_KEY)
        kw.setdefault("torch_threads", 0)  # leave torch's process-wide setting to other tests
        return load_settings(**kw)

    return make


@pytest.fixture
def empty_client(make_settings):
    """A running app with no maps (demo disabled)."""
    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(make_settings())
    with TestClient(app, raise_server_exceptions=False) as client:
        assert app.state.services.readiness.wait(30)
        yield client


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory, tiny_site):
    """``<dir>`` holding ``demo/tiny-seed0``: the suite's tiny site (``tests/conftest.py``, built
    once per session) laid out as the service's demo cache, so apps under test import it
    through the real demo path without building again."""
    import json

    from app.demo import demo_cache_dir, example_query, write_marker

    root = tmp_path_factory.mktemp("tiny-demo")
    cache = demo_cache_dir(root, "tiny", 0)
    shutil.copytree(tiny_site["capture"], cache / "sim")
    meta = json.loads((Path(tiny_site["bundle"]) / "bundle.json").read_text())
    shutil.copytree(tiny_site["bundle"], cache / "bundles" / meta["level"])
    write_marker(cache, preset="tiny", seed=0, site_id=meta["site"], bundles=[f"bundles/{meta['level']}"],
                 example=example_query(tiny_site["truth"], meta["site"], meta["level"]))
    return root


@pytest.fixture(scope="session")
def tiny_demo(tiny_cache):
    from app.demo import demo_cache_dir, load_cached

    return load_cached(demo_cache_dir(tiny_cache, "tiny", 0))


@pytest.fixture(scope="session")
def tiny_bundle(tiny_demo) -> Path:
    """Path of the tiny site's (first) level bundle (read-only: copy before modifying)."""
    return tiny_demo.bundles[0]


def seed_data_dir(tiny_cache: Path, data_dir: Path) -> Path:
    dst = data_dir / "demo"
    dst.mkdir(parents=True, exist_ok=True)
    if not (dst / "tiny-seed0").exists():
        shutil.copytree(tiny_cache / "demo" / "tiny-seed0", dst / "tiny-seed0")
    return data_dir


def start_client(settings):
    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(settings)
    client = TestClient(app, raise_server_exceptions=False)
    client.__enter__()
    assert app.state.services.readiness.wait(120), app.state.services.readiness.detail
    return client


@pytest.fixture(scope="session")
def served_app():
    """``served_app(settings_kwargs, data_dir) -> TestClient`` (entered; the caller exits it),
    with ``data_dir`` seeded with the built tiny demo."""

    def make(tiny_cache: Path, data_dir: Path, **kw):
        from app.settings import load_settings

        seed_data_dir(tiny_cache, data_dir)
        kw.setdefault("demo_preset", "tiny")
        kw.setdefault("viewer", False)
        kw.setdefault("admin_keys", ADMIN_KEY)
        kw.setdefault("torch_threads", 0)
        return start_client(load_settings(data_dir=data_dir, **kw))

    return make


@pytest.fixture(scope="session")
def tiny_client(tiny_cache, tmp_path_factory):
    """One shared app serving the tiny demo site (read-only tests only)."""
    from app.settings import load_settings

    data = seed_data_dir(tiny_cache, tmp_path_factory.mktemp("served"))
    settings = load_settings(data_dir=data, demo_preset="tiny", viewer=False, admin_keys=ADMIN_KEY,
                             torch_threads=0)
    client = start_client(settings)
    yield client
    client.__exit__(None, None, None)


@pytest.fixture
def fresh_tiny_client(tiny_cache, tmp_path):
    """A private app serving the tiny demo (for tests that change maps)."""
    from app.settings import load_settings

    data = seed_data_dir(tiny_cache, tmp_path / "data")
    settings = load_settings(data_dir=data, demo_preset="tiny", viewer=False, admin_keys=ADMIN_KEY,
                             torch_threads=0)
    client = start_client(settings)
    yield client
    client.__exit__(None, None, None)


@pytest.fixture(scope="session")
def tiny_query(tiny_client, tiny_demo) -> dict:
    """A valid query body on the tiny site."""
    import copy

    return copy.deepcopy(tiny_demo.example)


@pytest.fixture(scope="session")
def admin_key() -> str:
    return ADMIN_KEY


@pytest.fixture(scope="session")
def auth() -> dict[str, str]:
    """Admin request headers."""
    return {"Authorization": f"Bearer {ADMIN_KEY}"}


@pytest.fixture(scope="session")
def problem():
    """``problem(resp, status, code) -> body``: assert an RFC 9457 problem response."""
    return assert_problem


def assert_problem(resp, status: int, code: str) -> dict:
    assert resp.status_code == status, (resp.status_code, resp.text)
    assert resp.headers["content-type"].startswith("application/problem+json"), resp.headers
    body = resp.json()
    assert body["status"] == status and body["code"] == code, body
    for k in ("type", "title", "detail", "instance"):
        assert k in body, body
    assert "Traceback" not in resp.text
    return body


def clone_bundle(src: Path, dst: Path, meta: dict | None = None, graph_fn=None) -> Path:
    """Copy a bundle, updating ``bundle.json`` keys and optionally rewriting its graph
    (``graph_fn(TopoGraph) -> TopoGraph``; the file hash is updated)."""
    import json

    from lamp_core.bundle import sha256_file

    shutil.copytree(src, dst)
    m = json.loads((dst / "bundle.json").read_text())
    m.update(meta or {})
    if graph_fn is not None:
        from lamp_core.graph import TopoGraph

        g = graph_fn(TopoGraph.load(dst / "graph.npz"))
        (dst / "graph.npz").unlink()
        g.save(dst / "graph.npz")
        m["files"]["graph.npz"] = sha256_file(dst / "graph.npz")
    (dst / "bundle.json").write_text(json.dumps(m, indent=1))
    return dst


@pytest.fixture(scope="session")
def clone():
    """``clone(src, dst, meta=None, graph_fn=None) -> dst``: a modified copy of a bundle."""
    return clone_bundle


def comparable_answer(d: dict, *, drop: tuple[str, ...] = ("query_id", "timing_ms")) -> dict:
    """A query answer without what differs between two runs of the same query: its id, timings
    and every ``stamp`` (time of answer) — and whatever else ``drop`` names at the top level."""

    def strip(o):
        if isinstance(o, dict):
            return {k: strip(v) for k, v in o.items() if k != "stamp"}
        if isinstance(o, list):
            return [strip(v) for v in o]
        return o

    return strip({k: v for k, v in d.items() if k not in drop})


@pytest.fixture(scope="session")
def comparable():
    """``comparable(answer, drop=...) -> dict``: see :func:`comparable_answer`."""
    return comparable_answer


@pytest.fixture
def pg_url():
    """A fresh, empty database on the ``LAMP_TEST_DATABASE_URL`` server, dropped afterwards."""
    if not PG_URL:
        pytest.skip("LAMP_TEST_DATABASE_URL is not set: start a server with `eval \"$(bash scripts/pg.sh "
                    "start)\"` (.ci/run does)")
    import uuid

    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"lamp_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(PG_URL).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(scope="session")
def app_client():
    """``app_client(settings) -> TestClient``: a started app, ready (the caller exits it)."""
    return start_client


@pytest.fixture(scope="session")
def seed_demo(tiny_cache):
    """``seed_demo(data_dir) -> data_dir``, seeded with the built tiny demo cache."""
    return lambda data_dir: seed_data_dir(tiny_cache, data_dir)
