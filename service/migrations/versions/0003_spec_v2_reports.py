"""Reports stored before SPEC v2 get `termination: "arrival"`; every succeeded job's gate verdict
is copied out of its report.

Every report made before SPEC v2 was scored by the v1 rule, which SPEC v2 calls "arrival": the
field is added as what it was, so that the typed report model (`termination` required) reads
old rows instead of failing on them, and a reader can tell v1 numbers from v2 ones. Jobs that
finished before revision 0002 have no `gate_passed`; it is filled from `result.gate.passed`, so
that verdicts (API lists, dashboard, metrics) read the column alone.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

jobs = sa.table("jobs", sa.column("id", sa.String), sa.column("result", sa.JSON), sa.column("gate_passed", sa.Boolean))


def upgrade() -> None:
    conn = op.get_bind()
    rows = conn.execute(sa.select(jobs.c.id, jobs.c.result, jobs.c.gate_passed).where(jobs.c.result.is_not(None))).all()
    for job_id, result, gate_passed in rows:
        if not isinstance(result, dict):
            continue
        values: dict[str, object] = {}
        if "termination" not in result:
            values["result"] = {**result, "termination": "arrival"}
        gate = result.get("gate")
        if gate_passed is None and isinstance(gate, dict) and isinstance(gate.get("passed"), bool):
            values["gate_passed"] = gate["passed"]
        if values:
            conn.execute(sa.update(jobs).where(jobs.c.id == job_id).values(**values))


def downgrade() -> None:
    pass  # the added field is true of the old reports; nothing to undo
