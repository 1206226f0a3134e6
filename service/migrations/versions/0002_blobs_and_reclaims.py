"""Policy files in the database (policy_blobs); per job, reclaimed attempts and gate verdict.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "policy_blobs",
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.Column("size_bytes", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("sha256", name="pk_policy_blobs"),
    )
    with op.batch_alter_table("jobs") as batch:  # batch: SQLite alters by copying the table
        batch.add_column(sa.Column("reclaims", sa.Integer(), nullable=False, server_default="0"))
        batch.add_column(sa.Column("gate_passed", sa.Boolean(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("gate_passed")
        batch.drop_column("reclaims")
    op.drop_table("policy_blobs")
