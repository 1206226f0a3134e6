"""Per job, how its report is stored (result_format): the tag of the JSON `Report` serialised
(harvest_core.evaluation.report.report_format), which the API then returns as it is.

Nullable: reports stored before, and results stored otherwise (a sweep's tasks), have none and
are validated when read, as before.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:  # batch: SQLite alters by copying the table
        batch.add_column(sa.Column("result_format", sa.String(64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("result_format")
