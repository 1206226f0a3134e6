"""A policy's name and version tags (set at upload, listed with ?name=, the dashboard's history
of one name over its versions). Nullable: policies uploaded before have neither. One version of
a name per API key (NULLs are distinct, so untagged uploads never collide).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("policies") as batch:  # batch: SQLite alters by copying the table
        batch.add_column(sa.Column("name", sa.String(100), nullable=True))
        batch.add_column(sa.Column("version", sa.String(64), nullable=True))
        batch.create_unique_constraint("uq_policies_owner_name_version", ["owner", "name", "version"])
    op.create_index("ix_policies_owner_name_id", "policies", ["owner", "name", "id"])


def downgrade() -> None:
    op.drop_index("ix_policies_owner_name_id", table_name="policies")
    with op.batch_alter_table("policies") as batch:
        batch.drop_constraint("uq_policies_owner_name_version", type_="unique")
        batch.drop_column("version")
        batch.drop_column("name")
