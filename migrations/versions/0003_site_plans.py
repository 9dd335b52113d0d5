"""Site files: the levels, lifts and stairs of a multi-floor site, versioned per site.

Revision ID: 0003_site_plans
Revises: 0002_shared_maps
Create Date: 2026-12-15
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003_site_plans"
down_revision = "0002_shared_maps"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "site_plans",
        sa.Column("site_id", sa.String(length=128), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("document", sa.JSON(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("source", sa.String(length=255), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("site_id", "version", name=op.f("pk_site_plans")),
    )


def downgrade() -> None:
    op.drop_table("site_plans")
