"""Which job stored which per-episode blob (harvest_store.tables.episode_blobs), so that the
blobs count toward their owner's storage quota. Jobs that succeeded before have no rows: their
episodes, if any, stay uncounted.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "episode_blobs",
        sa.Column("job_id", sa.String(40), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("owner", sa.String(40), nullable=False),
        sa.Column("size_bytes", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("job_id", "sha256", name="pk_episode_blobs"),
    )
    op.create_index("ix_episode_blobs_owner_sha256", "episode_blobs", ["owner", "sha256"])


def downgrade() -> None:
    op.drop_index("ix_episode_blobs_owner_sha256", table_name="episode_blobs")
    op.drop_table("episode_blobs")
