"""Maps shared through the database: content-addressed blobs, level files, map heads.

Existing levels get a ``map_heads`` row (their current version), and — when the bundle
directory a level row names is readable from the machine that runs the upgrade — their
files are copied into ``blobs`` / ``level_files``, after checking every file's sha256
against ``bundle.json``. A level whose files cannot be read keeps loading from its
``bundle_path`` on that machine only (re-import it to share it).

Revision ID: 0002_shared_maps
Revises: 0001_initial
Create Date: 2026-12-15
"""
from __future__ import annotations

import hashlib
import json
import logging
from datetime import datetime, timezone
from pathlib import Path

import sqlalchemy as sa
from alembic import context, op

revision = "0002_shared_maps"
down_revision = "0001_initial"
branch_labels = None
depends_on = None

log = logging.getLogger("alembic.runtime.migration")


def upgrade() -> None:
    op.create_table(
        "blobs",
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("size", sa.BigInteger(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("sha256", name=op.f("pk_blobs")),
    )
    op.create_table(
        "level_files",
        sa.Column("level_pk", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=255), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.ForeignKeyConstraint(["level_pk"], ["levels.id"], name=op.f("fk_level_files_level_pk_levels"),
                                ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["sha256"], ["blobs.sha256"], name=op.f("fk_level_files_sha256_blobs")),
        sa.PrimaryKeyConstraint("level_pk", "name", name=op.f("pk_level_files")),
    )
    op.create_index(op.f("ix_level_files_sha256"), "level_files", ["sha256"], unique=False)
    op.create_table(
        "map_heads",
        sa.Column("site_id", sa.String(length=128), nullable=False),
        sa.Column("level_name", sa.String(length=128), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("site_id", "level_name", name=op.f("pk_map_heads")),
    )
    _share_existing_levels(op.get_bind())


def _share_existing_levels(conn) -> None:
    if context.is_offline_mode():  # rendering SQL: there are no rows to read
        return
    sites = sa.table("sites", sa.column("id", sa.Integer), sa.column("site_id", sa.String))
    levels = sa.table("levels", sa.column("id", sa.Integer), sa.column("site_pk", sa.Integer),
                      sa.column("level_name", sa.String), sa.column("version", sa.Integer),
                      sa.column("sha256", sa.String), sa.column("bundle_path", sa.String))
    blobs = sa.table("blobs", sa.column("sha256", sa.String), sa.column("size", sa.BigInteger),
                     sa.column("data", sa.LargeBinary), sa.column("created_at", sa.DateTime(timezone=True)))
    level_files = sa.table("level_files", sa.column("level_pk", sa.Integer), sa.column("name", sa.String),
                           sa.column("sha256", sa.String))
    heads = sa.table("map_heads", sa.column("site_id", sa.String), sa.column("level_name", sa.String),
                     sa.column("version", sa.Integer), sa.column("sha256", sa.String),
                     sa.column("updated_at", sa.DateTime(timezone=True)))
    now = datetime.now(timezone.utc)
    rows = conn.execute(sa.select(levels.c.id, levels.c.version, levels.c.sha256, levels.c.bundle_path,
                                  sites.c.site_id, levels.c.level_name)
                        .join(sites, sites.c.id == levels.c.site_pk)).all()
    for pk, version, digest, path, site_id, level_name in rows:
        conn.execute(heads.insert().values(site_id=site_id, level_name=level_name, version=version,
                                           sha256=digest, updated_at=now))
        files = _read_bundle(Path(path))
        if files is None:
            log.warning("level %s/%s: bundle files at %s are not readable here; it is not shared "
                        "(re-import it)", site_id, level_name, path)
            continue
        for name, (sha, data) in files.items():
            if conn.execute(sa.select(blobs.c.sha256).where(blobs.c.sha256 == sha)).first() is None:
                conn.execute(blobs.insert().values(sha256=sha, size=len(data), data=data, created_at=now))
            conn.execute(level_files.insert().values(level_pk=pk, name=name, sha256=sha))


def _read_bundle(root: Path) -> dict[str, tuple[str, bytes]] | None:
    """``{name: (sha256, bytes)}`` of ``bundle.json`` and the files it lists, if all are readable
    and match their hashes; else None."""
    try:
        raw = (root / "bundle.json").read_bytes()
        listed = json.loads(raw)["files"]
        out = {"bundle.json": (hashlib.sha256(raw).hexdigest(), raw)}
        for name, want in listed.items():
            if Path(name).name != name:
                return None
            data = (root / name).read_bytes()
            got = hashlib.sha256(data).hexdigest()
            if got != want:
                return None
            out[name] = (got, data)
        return out
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def downgrade() -> None:
    op.drop_table("map_heads")
    op.drop_index(op.f("ix_level_files_sha256"), table_name="level_files")
    op.drop_table("level_files")
    op.drop_table("blobs")
