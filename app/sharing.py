"""Maps shared through the database, and swaps that reach every replica.

**Storage.** A bundle's files (``bundle.json`` and the files it lists) are stored in the
database as content-addressed blobs (table ``blobs``, keyed by the sha256 of the bytes;
``level_files`` names them per level). They are written in the same transaction as the
level's rows, so a map is in the database whole or not at all — a replica killed mid-import
leaves nothing behind. Each replica materialises a bundle into its own data dir
(``maps/<site>/<level>/v<version>``) before loading it: every blob's sha256 is checked
against its key, then every file against ``bundle.json``, then the bundle digest against
the level row. Nothing half-written or unverified is ever served.

**Propagation.** ``map_heads`` holds the current version of each (site, level), or a
tombstone after a delete. :class:`MapSync` compares it with the replica's registry and loads
what is newer, at least every ``LAMP_SYNC_INTERVAL_S`` seconds; on PostgreSQL a ``LISTEN``
connection wakes it as soon as an import commits (``NOTIFY`` on channel :data:`CHANNEL`).
The registry only moves forward (:meth:`MapRegistry.install`), so a late or stale sync can
never make a replica answer with an older version than one it has served.
"""

from __future__ import annotations

import hashlib
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sqlalchemy import delete, exists, insert, select, update
from sqlalchemy.orm import Session

from lamp_core.errors import BundleError

from .db import insert_ignore, is_postgres, listen_conninfo, notify, ping
from .models import Blob, Level, LevelFile, MapHead, Site

log = logging.getLogger("lamp.sharing")

CHANNEL = "lamp_maps"
"""PostgreSQL ``NOTIFY`` channel; the payload is ``<site_id>/<level_name>/<version>``."""


def _now() -> datetime:
    return datetime.now(timezone.utc)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ---------------------------------------------------------------------- writes (in the import transaction)
def claim_version(session: Session, site_id: str, level_name: str) -> int:
    """Lock the (site, level) head row for this transaction and return the last version handed
    out (0 if none). Imports and deletes of one level, from any replica, run one at a time."""
    insert_ignore(session, MapHead, [{"site_id": site_id, "level_name": level_name, "version": 0,
                                      "sha256": None, "updated_at": _now()}])
    head = session.execute(select(MapHead.version).where(MapHead.site_id == site_id,
                                                          MapHead.level_name == level_name)
                           .with_for_update()).scalar_one()
    return int(head)


def set_head(session: Session, site_id: str, level_name: str, version: int, digest: str | None) -> None:
    """Point the head at ``version`` (``digest`` None: deleted) and notify the other replicas
    (delivered when the transaction commits)."""
    head = session.get(MapHead, (site_id, level_name))
    head.version, head.sha256, head.updated_at = version, digest, _now()
    session.flush()
    notify(session, CHANNEL, f"{site_id}/{level_name}/{version}")


def write_blobs(session: Session, root: Path, meta: dict) -> dict[str, str]:
    """Store ``bundle.json`` and the files it lists as blobs (those not stored yet); returns
    ``{file name: sha256}``. Each file is hashed from the bytes that are stored."""
    digests: dict[str, str] = {}
    for name in ["bundle.json"] + [str(n) for n in meta["files"]]:
        data = (root / name).read_bytes()
        sha = digests[name] = sha256_bytes(data)
        if name != "bundle.json" and sha != meta["files"][name]:
            raise BundleError(f"{root}: sha256 mismatch for {name!r} while storing it")
        stored = session.scalar(select(Blob.data).where(Blob.sha256 == sha))
        if stored is None:
            insert_ignore(session, Blob, [{"sha256": sha, "size": len(data), "data": data, "created_at": _now()}])
        elif sha256_bytes(stored) != sha:  # a damaged copy: this import repairs it
            log.warning("blob %s… of %s was damaged in the database; rewriting it", sha[:12], name)
            session.execute(update(Blob).where(Blob.sha256 == sha).values(data=data, size=len(data)))
    return digests


def name_files(session: Session, level_pk: int, digests: dict[str, str]) -> None:
    """Make ``digests`` (``{file name: sha256}``) the files of level ``level_pk``."""
    session.execute(delete(LevelFile).where(LevelFile.level_pk == level_pk))
    session.execute(insert(LevelFile), [{"level_pk": level_pk, "name": n, "sha256": d} for n, d in digests.items()])


def drop_unused_blobs(session: Session) -> int:
    """Delete blobs that no level names any more; returns how many."""
    res = session.execute(delete(Blob).where(~exists().where(LevelFile.sha256 == Blob.sha256))
                          .execution_options(synchronize_session=False))
    return int(res.rowcount or 0)


# ---------------------------------------------------------------------- reads
@dataclass(frozen=True)
class LevelRecord:
    """What the database says a replica should serve for one level."""

    site_id: str
    level_name: str
    version: int
    sha256: str
    bundle_path: Path
    """Where the importing replica kept the bundle (used only for levels imported before
    files were shared, which have no ``level_files``)."""


def level_record(session: Session, site_id: str, level_name: str) -> LevelRecord | None:
    row = session.execute(select(Level.version, Level.sha256, Level.bundle_path).join(Level.site)
                          .where(Site.site_id == site_id, Level.level_name == level_name)).first()
    if row is None:
        return None
    return LevelRecord(site_id, level_name, int(row.version), row.sha256, Path(row.bundle_path))


def local_copy_ok(path: Path, digest: str) -> bool:
    """True when ``path`` holds a complete bundle whose files match ``bundle.json`` and whose
    digest is ``digest``."""
    from lamp_core.bundle import bundle_digest, verify_bundle

    if not (path / "bundle.json").is_file():
        return False
    try:
        return bundle_digest(verify_bundle(path)) == digest
    except (BundleError, OSError, ValueError):
        return False


def materialize(session: Session, site_id: str, level_name: str, maps_dir: Path) -> tuple[LevelRecord, Path] | None:
    """Write the level's current bundle from the database into
    ``maps_dir/<site>/<level>/v<version>`` (reusing a verified local copy); returns the record
    and the directory, or None when the level is gone. Raises :class:`BundleError` when a blob
    or file fails its hash check, or the level's files are not in the database."""
    from lamp_core.bundle import bundle_digest, verify_bundle
    from lamp_core.fsio import replace_dir, staging_dir

    rec = level_record(session, site_id, level_name)
    if rec is None:
        return None
    dest = maps_dir / site_id / level_name / f"v{rec.version}"
    if local_copy_ok(dest, rec.sha256):
        return rec, dest
    # One statement, one snapshot: the level's version and its files agree.
    rows = session.execute(select(Level.version, LevelFile.name, Blob.sha256, Blob.data)
                           .join(Level.site).join(LevelFile, LevelFile.level_pk == Level.id)
                           .join(Blob, Blob.sha256 == LevelFile.sha256)
                           .where(Site.site_id == site_id, Level.level_name == level_name)).all()
    if not rows:
        if local_copy_ok(rec.bundle_path, rec.sha256):  # imported before files were shared
            return rec, rec.bundle_path
        raise BundleError(f"{site_id}/{level_name} v{rec.version}: the database holds no files for this map "
                          f"and {rec.bundle_path} is not a valid copy here; re-import it")
    version = int(rows[0].version)
    if version != rec.version:  # replaced between the two reads: take the newer snapshot
        rec = LevelRecord(site_id, level_name, version, rec.sha256, rec.bundle_path)
        dest = maps_dir / site_id / level_name / f"v{version}"
    with staging_dir(dest) as tmp:
        for r in rows:
            if Path(r.name).name != r.name or r.name in (".", ".."):
                raise BundleError(f"{site_id}/{level_name}: stored file name {r.name!r} is not a plain name")
            got = sha256_bytes(r.data)
            if got != r.sha256:
                raise BundleError(f"{site_id}/{level_name}: blob {r.sha256[:12]}… of {r.name!r} is corrupt "
                                  f"(its bytes hash to {got[:12]}…)")
            (tmp / r.name).write_bytes(r.data)
        meta = verify_bundle(tmp)
        digest = bundle_digest(meta)
        if version == rec.version and digest != rec.sha256:
            raise BundleError(f"{site_id}/{level_name} v{version}: stored files hash to {digest[:12]}…, the "
                              f"level row says {rec.sha256[:12]}…")
        replace_dir(tmp, dest)
    return LevelRecord(site_id, level_name, version, digest, rec.bundle_path), dest


# ---------------------------------------------------------------------- health
def replica_id() -> str:
    """This process, as health reports name it (``host:pid``, read at each call: workers forked from
    one supervisor each have their own pid)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def replica_report(db, registry, sync: "MapSync | None") -> dict[str, Any]:
    """What ``/healthz`` and ``/readyz`` say about this replica: its database connection, the
    map versions it serves, and how it follows the other replicas."""
    return {"replica": replica_id(), "database": ping(db), "maps": registry.versions(),
            "sync": sync.status() if sync is not None else None}


# ---------------------------------------------------------------------- propagation
class MapSync:
    """Keeps one replica's registry on the database's current versions (see module doc)."""

    def __init__(self, store, engine, interval_s: float, listen: bool = True) -> None:
        self.store = store
        self.registry = store.registry
        self.engine = engine
        self.interval_s = float(interval_s)
        self.listen = bool(listen) and is_postgres(self.engine)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._failed: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()
        self.listening = False
        self.last_sync: float | None = None
        """``time.time()`` of the last completed sync."""
        self.last_error: str | None = None
        self.syncs = 0
        self.notifications = 0

    def start(self) -> None:
        with self._lock:
            if self._threads or self._stop.is_set():
                return
            targets = [(self._poll_loop, "lamp-sync")] + ([(self._listen_loop, "lamp-listen")] if self.listen else [])
            for fn, name in targets:
                t = threading.Thread(target=fn, name=name, daemon=True)
                t.start()
                self._threads.append(t)
        log.info("map sync: %s every %.1f s", "LISTEN/NOTIFY + polling" if self.listen else "polling",
                 self.interval_s)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        for t in list(self._threads):
            t.join(timeout)

    def wake(self) -> None:
        self._wake.set()

    def status(self) -> dict[str, Any]:
        return {"mode": "listen+poll" if self.listen else "poll", "interval_s": self.interval_s,
                "listening": self.listening, "syncs": self.syncs, "notifications": self.notifications,
                "last_sync_age_s": None if self.last_sync is None else round(time.time() - self.last_sync, 3),
                "last_error": self.last_error}

    # ------------------------------------------------------------------ one pass
    def sync_once(self) -> list[str]:
        """Bring the registry up to the database's heads; returns what changed (``site/level@vN``)."""
        with self._lock:
            with self.store.sessions() as s:
                heads = s.execute(select(MapHead.site_id, MapHead.level_name, MapHead.version,
                                         MapHead.sha256)).all()
            changed = []
            for site_id, level_name, version, digest in heads:
                key = (site_id, level_name)
                known = self.registry.known_version(site_id, level_name)  # resident or evicted
                if digest is None:
                    if known is not None and known <= version:
                        changed.append(f"{site_id}/{level_name}@deleted")
                    self.registry.remove(site_id, level_name, version=version)
                    continue
                if (known is not None and known >= version) or self._failed.get(key) == version:
                    continue
                if known is not None and self.registry.peek(site_id, level_name) is None:
                    # evicted under the memory budget: the new version loads on first use
                    self.registry.register_evicted(site_id, level_name, version, digest, Path())
                    changed.append(f"{site_id}/{level_name}@v{version} (not loaded)")
                    continue
                entry = self.store.load_level(site_id, level_name)
                if entry is None:
                    self._failed[key] = version
                elif self.registry.peek(site_id, level_name) is entry:
                    self._failed.pop(key, None)
                    changed.append(f"{site_id}/{level_name}@v{entry.version}")
            self.syncs += 1
            self.last_sync = time.time()
            self.last_error = None
        if changed:
            log.info("map sync: %s", ", ".join(changed))
        return changed

    # ------------------------------------------------------------------ threads
    def _poll_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.interval_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.sync_once()
            except Exception as e:  # noqa: BLE001 - the database may be away; retry next round
                self.last_error = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
                log.warning("map sync failed (retrying in %.1f s): %s", self.interval_s, self.last_error)

    def _listen_loop(self) -> None:
        import psycopg

        conninfo = listen_conninfo(self.engine)
        backoff = 0.5
        while not self._stop.is_set():
            try:
                with psycopg.connect(conninfo, autocommit=True, application_name="lamp-listen",
                                     connect_timeout=10) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    self.listening = True
                    backoff = 0.5
                    self._wake.set()  # catch up on anything committed before LISTEN took effect
                    while not self._stop.is_set():
                        for _n in conn.notifies(timeout=1.0):
                            self.notifications += 1
                            self._wake.set()
            except Exception as e:  # noqa: BLE001 - polling keeps propagating meanwhile
                self.listening = False
                if self._stop.is_set():
                    return
                log.warning("LISTEN connection lost (%s: %s); polling every %.1f s, reconnecting in %.1f s",
                            type(e).__name__, e, self.interval_s, backoff)
                self._stop.wait(backoff)
                backoff = min(backoff * 2, 30.0)
            finally:
                self.listening = False
