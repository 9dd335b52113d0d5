"""Database engine, sessions and migrations.

The URL is the only thing that differs between SQLite (default, a file in the data dir,
WAL journal, foreign keys on) and PostgreSQL (``postgresql+psycopg://...``). The schema is
created and upgraded by Alembic (``migrations/``) at start-up, never by ``create_all``.

Several replicas may share one PostgreSQL database: :func:`exclusive` serialises one-off
work between them (a session advisory lock, released by the server if the holder dies),
:func:`notify` / :func:`listen_conninfo` carry swap notices (``LISTEN/NOTIFY``), and
:func:`insert_ignore` writes rows that another replica may write at the same time.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger("lamp.db")

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"
"""Alembic script directory (``env.py`` + ``versions/``)."""


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    try:
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA busy_timeout=10000")
    finally:
        cur.close()


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets WAL, foreign keys and a busy timeout on every connection."""
    u = make_url(url)
    kwargs: dict = {"pool_pre_ping": True}
    if u.get_backend_name() == "sqlite":
        db = u.database
        if db and db != ":memory:" and not db.startswith("file:"):
            Path(db).expanduser().parent.mkdir(parents=True, exist_ok=True)
        kwargs["connect_args"] = {"check_same_thread": False, "timeout": 10}
        engine = create_engine(u, **kwargs)
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    if u.get_backend_name() == "postgresql" and u.get_driver_name() == "psycopg":
        kwargs["connect_args"] = {"application_name": APPLICATION_NAME, "connect_timeout": 5}
    return create_engine(u, **kwargs)


APPLICATION_NAME = "lamp"
"""``application_name`` of the service's PostgreSQL connections (visible in ``pg_stat_activity``)."""


def is_postgres(engine: Engine) -> bool:
    return engine.dialect.name == "postgresql"


def ping(engine: Engine) -> dict[str, Any]:
    """``{"ok", "backend", "latency_ms"}`` (plus ``"error"``) from one ``SELECT 1``."""
    t0 = time.perf_counter()
    out: dict[str, Any] = {"backend": engine.dialect.name}
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        out.update(ok=True, latency_ms=round((time.perf_counter() - t0) * 1e3, 2))
    except Exception as e:  # noqa: BLE001 - reported, not raised
        out.update(ok=False, error=f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}")
    return out


def insert_ignore(session: Session, model, rows: list[dict]) -> None:
    """``INSERT ... ON CONFLICT DO NOTHING`` (PostgreSQL and SQLite): rows that another
    transaction inserts at the same time are kept, not an error."""
    if not rows:
        return
    name = session.get_bind().dialect.name
    if name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    elif name == "sqlite":
        from sqlalchemy.dialects.sqlite import insert
    else:  # pragma: no cover - only the two supported backends
        raise NotImplementedError(f"insert_ignore on {name}")
    session.execute(insert(model).on_conflict_do_nothing(), rows)


def notify(session: Session, channel: str, payload: str) -> None:
    """``pg_notify(channel, payload)`` inside the session's transaction (delivered at commit;
    nothing on SQLite, whose replicas poll)."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_notify(:c, :p)"), {"c": channel, "p": payload})


def listen_conninfo(engine: Engine) -> str:
    """A libpq URL for a dedicated ``LISTEN`` connection (psycopg, outside the pool)."""
    u = engine.url.set(drivername="postgresql")
    return u.render_as_string(hide_password=False)


def _lock_key(name: str) -> int:
    """A stable signed 64-bit advisory-lock key for ``name``."""
    return int.from_bytes(hashlib.sha256(f"lamp:{name}".encode()).digest()[:8], "big", signed=True)


@contextmanager
def exclusive(engine: Engine, name: str, on_wait: Callable[[], None] | None = None) -> Iterator[None]:
    """Hold a lock named ``name`` shared by every replica on the database.

    PostgreSQL: a session advisory lock on a dedicated connection (the server drops it if the
    holder dies). SQLite: an ``flock`` on a file beside the database (replicas of one SQLite
    file share a machine). ``on_wait()`` is called once if another holder makes us wait.
    """
    if is_postgres(engine):
        key = _lock_key(name)
        with engine.connect() as conn:
            got = conn.execute(text("SELECT pg_try_advisory_lock(:k)"), {"k": key}).scalar()
            conn.commit()
            if not got:
                if on_wait is not None:
                    on_wait()
                conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": key})
                conn.commit()
            try:
                yield
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": key})
                conn.commit()
        return
    db = engine.url.database
    if engine.dialect.name != "sqlite" or not db or db == ":memory:" or db.startswith("file:"):
        yield
        return
    import fcntl

    path = Path(db).expanduser().with_name(Path(db).name + f".{name}.lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A transaction: commit on success, roll back on error."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def alembic_config(url: str | None = None):
    """An Alembic config pointing at ``migrations/`` (no ``alembic.ini`` needed)."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url is not None:
        # ConfigParser interpolates '%': escape it (URL-encoded passwords).
        cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def run_migrations(engine: Engine, revision: str = "head") -> None:
    """Upgrade the database behind ``engine`` to ``revision`` (programmatic ``alembic upgrade``)."""
    from alembic import command

    cfg = alembic_config()
    # Replicas starting together on one database upgrade it one at a time (the others then
    # find it at head); Alembic's context is process-global, so this also serialises threads.
    with exclusive(engine, "migrations"), engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)
    log.info("database schema at revision %s (%s)", revision, engine.url.render_as_string(hide_password=True))
