"""Initial schema: sites, levels, nodes, edges.

Revision ID: 0001_initial
Revises:
Create Date: 2025-01-01
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001_initial"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "sites",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("site_id", sa.String(length=128), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_sites")),
    )
    op.create_index(op.f("ix_sites_site_id"), "sites", ["site_id"], unique=True)

    op.create_table(
        "levels",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("site_pk", sa.Integer(), nullable=False),
        sa.Column("level_name", sa.String(length=128), nullable=False),
        sa.Column("elevation", sa.Float(), nullable=False),
        sa.Column("bundle_path", sa.String(length=1024), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("encoder_id", sa.String(length=256), nullable=False),
        sa.Column("dimension", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("map_id", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("simulated", sa.Boolean(), nullable=False),
        sa.Column("node_count", sa.Integer(), nullable=False),
        sa.Column("edge_count", sa.Integer(), nullable=False),
        sa.Column("bounds", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["site_pk"], ["sites.id"], name=op.f("fk_levels_site_pk_sites"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_levels")),
        sa.UniqueConstraint("site_pk", "level_name", name="uq_levels_site_level"),
    )
    op.create_index(op.f("ix_levels_site_pk"), "levels", ["site_pk"], unique=False)

    op.create_table(
        "nodes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("level_pk", sa.Integer(), nullable=False),
        sa.Column("node_index", sa.Integer(), nullable=False),
        sa.Column("tx", sa.Float(), nullable=False),
        sa.Column("ty", sa.Float(), nullable=False),
        sa.Column("tz", sa.Float(), nullable=False),
        sa.Column("qx", sa.Float(), nullable=False),
        sa.Column("qy", sa.Float(), nullable=False),
        sa.Column("qz", sa.Float(), nullable=False),
        sa.Column("qw", sa.Float(), nullable=False),
        sa.Column("yaw", sa.Float(), nullable=False),
        sa.Column("scores", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["level_pk"], ["levels.id"], name=op.f("fk_nodes_level_pk_levels"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_nodes")),
        sa.UniqueConstraint("level_pk", "node_index", name="uq_nodes_level_index"),
    )
    op.create_index(op.f("ix_nodes_level_pk"), "nodes", ["level_pk"], unique=False)

    op.create_table(
        "edges",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("level_pk", sa.Integer(), nullable=False),
        sa.Column("u", sa.Integer(), nullable=False),
        sa.Column("v", sa.Integer(), nullable=False),
        sa.Column("length_m", sa.Float(), nullable=False),
        sa.Column("polyline", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["level_pk"], ["levels.id"], name=op.f("fk_edges_level_pk_levels"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_edges")),
    )
    op.create_index(op.f("ix_edges_level_pk"), "edges", ["level_pk"], unique=False)
    op.create_index("ix_edges_level_u_v", "edges", ["level_pk", "u", "v"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_edges_level_u_v", table_name="edges")
    op.drop_index(op.f("ix_edges_level_pk"), table_name="edges")
    op.drop_table("edges")
    op.drop_index(op.f("ix_nodes_level_pk"), table_name="nodes")
    op.drop_table("nodes")
    op.drop_index(op.f("ix_levels_site_pk"), table_name="levels")
    op.drop_table("levels")
    op.drop_index(op.f("ix_sites_site_id"), table_name="sites")
    op.drop_table("sites")
