"""Fair sharing and sweeps across workers: a job may be a child task of an evaluation
(`parent_id`), an evaluation split into tasks counts them (`tasks`), each claim's place in the
order of claims (`claim_seq`, for fair claims), and the indexes that fair claims and per-owner
quotas read.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("parent_id", sa.String(40), nullable=True))
        batch.add_column(sa.Column("tasks", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("claim_seq", sa.BigInteger(), nullable=True))
    op.create_index("ix_jobs_owner_status", "jobs", ["owner", "status"])
    op.create_index("ix_jobs_owner_claim_seq", "jobs", ["owner", "claim_seq"])
    op.create_index("ix_jobs_claim_seq", "jobs", ["claim_seq"])
    op.create_index("ix_jobs_parent_id", "jobs", ["parent_id"])


def downgrade() -> None:
    op.drop_index("ix_jobs_parent_id", table_name="jobs")
    op.drop_index("ix_jobs_claim_seq", table_name="jobs")
    op.drop_index("ix_jobs_owner_claim_seq", table_name="jobs")
    op.drop_index("ix_jobs_owner_status", table_name="jobs")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("claim_seq")
        batch.drop_column("tasks")
        batch.drop_column("parent_id")
