"""Migrations create the schema on an empty SQLite; WAL and foreign keys are on; models
and migrations agree (autogenerate finds nothing to add); constraints and cascades hold on
SQLite and (marked ``postgres``) PostgreSQL."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, select, text

from app.db import alembic_config, make_engine, make_session_factory, run_migrations, session_scope
from app.models import Base, Blob, Edge, Level, LevelFile, Node, Site


def _head() -> str:
    """The single head of the migration scripts (two heads would be a merge to make)."""
    from alembic.script import ScriptDirectory

    heads = ScriptDirectory.from_config(alembic_config()).get_heads()
    assert len(heads) == 1, f"migrations have several heads: {heads}"
    return heads[0]


def _engine(tmp_path):
    return make_engine(f"sqlite:///{tmp_path / 'sub' / 'lamp.db'}")


def test_migrations_create_schema(tmp_path):
    eng = _engine(tmp_path)
    run_migrations(eng)
    tables = set(inspect(eng).get_table_names())
    assert {"sites", "levels", "nodes", "edges", "alembic_version"} <= tables
    with eng.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == _head()
        diff = compare_metadata(MigrationContext.configure(c), Base.metadata)
    assert diff == [], f"models and migrations differ: {diff}"
    run_migrations(eng)  # idempotent
    eng.dispose()


def test_sqlite_pragmas(tmp_path):
    eng = _engine(tmp_path)
    with eng.connect() as c:
        assert c.execute(text("PRAGMA journal_mode")).scalar().lower() == "wal"
        assert c.execute(text("PRAGMA foreign_keys")).scalar() == 1
    eng.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request, tmp_path) -> str:
    """The test's database on each backend (PostgreSQL: a fresh database, see ``pg_url``)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'sub' / 'lamp.db'}"
    return request.getfixturevalue("pg_url")


def test_cascade_delete_and_unique(db_url):
    from sqlalchemy.exc import IntegrityError

    eng = make_engine(db_url)
    run_migrations(eng)
    sessions = make_session_factory(eng)
    with session_scope(sessions) as s:
        site = Site(site_id="s1")
        s.add(site)
        s.flush()
        lv = Level(site_pk=site.id, level_name="L1", bundle_path="/x", sha256="0" * 64, encoder_id="e",
                   dimension=3, version=1, map_id="m", simulated=True, node_count=1, edge_count=1, bounds={})
        s.add(lv)
        s.flush()
        s.add(Node(level_pk=lv.id, node_index=0, tx=0, ty=0, tz=0, qx=0, qy=0, qz=0, qw=1, yaw=0.0,
                   scores={"total": 1.0}))
        s.add(Edge(level_pk=lv.id, u=0, v=0, length_m=0.0, polyline=[[0, 0, 0]]))
        s.add(Blob(sha256="a" * 64, size=1, data=b"x"))
        s.flush()
        s.add(LevelFile(level_pk=lv.id, name="bundle.json", sha256="a" * 64))
    with pytest.raises(IntegrityError):
        with session_scope(sessions) as s:
            s.add(Level(site_pk=site.id, level_name="L1", bundle_path="/y", sha256="1" * 64, encoder_id="e",
                        dimension=3, version=1, map_id="", simulated=False, node_count=0, edge_count=0,
                        bounds={}))
    with pytest.raises(IntegrityError):  # a level file must name a stored blob
        with session_scope(sessions) as s:
            s.add(LevelFile(level_pk=lv.id, name="graph.npz", sha256="b" * 64))
    with session_scope(sessions) as s:
        s.delete(s.scalar(select(Site)))
    with sessions() as s:
        # Deleting the site removes its levels, nodes, edges and file names (FK ON DELETE CASCADE).
        assert s.scalars(select(Level)).all() == []
        assert s.scalars(select(Node)).all() == [] and s.scalars(select(Edge)).all() == []
        assert s.scalars(select(LevelFile)).all() == []
    eng.dispose()


def test_app_startup_migrates_empty_dir(empty_client, tmp_path):
    db = tmp_path / "data" / "lamp.db"
    assert db.is_file()
    eng = make_engine(f"sqlite:///{db}")
    assert "levels" in inspect(eng).get_table_names()
    eng.dispose()
