"""Database models (SQLAlchemy 2.0, typed): sites, levels, nodes, edges; shared map files.

A level row records one imported map bundle (its version and sha256); its sampled graph is
copied into ``nodes`` and ``edges`` so listings need no bundle load. The bundle's files are
stored in the database as content-addressed ``blobs`` (keyed by sha256) named per level in
``level_files``, so every replica on the database can load a map it has never seen.
``map_heads`` says which version of each (site, level) is current — or that it was deleted —
and is what replicas poll (or are notified about) to follow swaps.
Poses are ``T_world_camera`` with OpenCV camera axes; quaternions scalar last.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (JSON, BigInteger, Boolean, DateTime, Float, ForeignKey, Index, Integer, LargeBinary,
                        MetaData, String, UniqueConstraint)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class Site(Base):
    __tablename__ = "sites"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    site_id: Mapped[str] = mapped_column(String(128), unique=True, index=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    levels: Mapped[list["Level"]] = relationship(back_populates="site", cascade="all, delete-orphan",
                                                 passive_deletes=True, order_by="Level.elevation")


class Level(Base):
    __tablename__ = "levels"
    __table_args__ = (UniqueConstraint("site_pk", "level_name", name="uq_levels_site_level"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    site_pk: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"), index=True)
    level_name: Mapped[str] = mapped_column(String(128))
    elevation: Mapped[float] = mapped_column(Float, default=0.0)
    bundle_path: Mapped[str] = mapped_column(String(1024))
    sha256: Mapped[str] = mapped_column(String(64))
    encoder_id: Mapped[str] = mapped_column(String(256))
    dimension: Mapped[int] = mapped_column(Integer)
    version: Mapped[int] = mapped_column(Integer, default=1)
    """Increments on every replacement of this level's map."""
    map_id: Mapped[str] = mapped_column(String(64), default="")
    """The bundle's own id (``bundle.json`` ``map_id``)."""
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)
    """The map was built from a simulated sensor (``lamp_core.sim``)."""
    node_count: Mapped[int] = mapped_column(Integer, default=0)
    edge_count: Mapped[int] = mapped_column(Integer, default=0)
    bounds: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """``{"min": [x, y, z], "max": [x, y, z]}`` in metres."""

    site: Mapped[Site] = relationship(back_populates="levels")
    nodes: Mapped[list["Node"]] = relationship(back_populates="level", cascade="all, delete-orphan",
                                               passive_deletes=True, order_by="Node.node_index")
    edges: Mapped[list["Edge"]] = relationship(back_populates="level", cascade="all, delete-orphan",
                                               passive_deletes=True, order_by="Edge.id")
    files: Mapped[list["LevelFile"]] = relationship(back_populates="level", cascade="all, delete-orphan",
                                                    passive_deletes=True, order_by="LevelFile.name")


class Node(Base):
    __tablename__ = "nodes"
    __table_args__ = (UniqueConstraint("level_pk", "node_index", name="uq_nodes_level_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    level_pk: Mapped[int] = mapped_column(ForeignKey("levels.id", ondelete="CASCADE"), index=True)
    node_index: Mapped[int] = mapped_column(Integer)
    """Index of the node in the bundle's sampled graph (the API's ``node_id``)."""
    tx: Mapped[float] = mapped_column(Float)
    ty: Mapped[float] = mapped_column(Float)
    tz: Mapped[float] = mapped_column(Float)
    qx: Mapped[float] = mapped_column(Float)
    qy: Mapped[float] = mapped_column(Float)
    qz: Mapped[float] = mapped_column(Float)
    qw: Mapped[float] = mapped_column(Float)
    yaw: Mapped[float] = mapped_column(Float)
    """Heading (rad, CCW from +x) of the camera's optical axis."""
    scores: Mapped[dict[str, float]] = mapped_column(JSON, default=dict)
    """Sampling score terms (``view_coverage``, ``uncertainty``, ``sensitivity``, ``total``)."""

    level: Mapped[Level] = relationship(back_populates="nodes")


class Edge(Base):
    __tablename__ = "edges"
    __table_args__ = (Index("ix_edges_level_u_v", "level_pk", "u", "v"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    level_pk: Mapped[int] = mapped_column(ForeignKey("levels.id", ondelete="CASCADE"), index=True)
    u: Mapped[int] = mapped_column(Integer)
    v: Mapped[int] = mapped_column(Integer)
    length_m: Mapped[float] = mapped_column(Float)
    polyline: Mapped[list[list[float]]] = mapped_column(JSON, default=list)
    """Traversed positions from ``u`` to ``v``, endpoints included, ``[[x, y, z], ...]``."""

    level: Mapped[Level] = relationship(back_populates="edges")


class Blob(Base):
    """One file's bytes, content-addressed: the key is the sha256 of ``data``."""

    __tablename__ = "blobs"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(BigInteger)
    """Bytes in ``data``."""
    data: Mapped[bytes] = mapped_column(LargeBinary)
    """The file (``bytea`` on PostgreSQL, ``BLOB`` on SQLite)."""
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class LevelFile(Base):
    """A file of a level's current bundle: its name in the bundle directory and its blob."""

    __tablename__ = "level_files"

    level_pk: Mapped[int] = mapped_column(ForeignKey("levels.id", ondelete="CASCADE"), primary_key=True)
    name: Mapped[str] = mapped_column(String(255), primary_key=True)
    """File name inside the bundle (``bundle.json``, ``field.safetensors``, ...)."""
    sha256: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"), index=True)

    level: Mapped[Level] = relationship(back_populates="files")


class MapHead(Base):
    """The current version of a (site, level) map, kept after a delete (``sha256`` NULL) so
    versions never repeat and replicas can tell a delete from a snapshot that predates an import."""

    __tablename__ = "map_heads"

    site_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    level_name: Mapped[str] = mapped_column(String(128), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, default=0)
    """Last version handed out (the served one, or the one that was deleted)."""
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    """Digest of the current bundle; NULL when the level was deleted."""
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class SitePlan(Base):
    """One version of a site's site file (``lamp-site/1``: levels, lifts, stairs), as imported.

    Keyed by the site id (not the ``sites`` row) so versions never repeat, even across a delete
    and re-import of the site's maps; the current plan is the highest version.
    """

    __tablename__ = "site_plans"

    site_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    document: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The validated site document (``lamp_core.site.SiteSpec.to_dict``, bundle paths left out)."""
    sha256: Mapped[str] = mapped_column(String(64))
    """sha256 of the document as imported (the uploaded text)."""
    source: Mapped[str] = mapped_column(String(255), default="")
    """File name the document came from (what errors named)."""
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
