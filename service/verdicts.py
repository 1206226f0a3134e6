"""The gate verdict of listed jobs, without loading their reports.

A list leaves the reports (140-225 KB each) in the database; the verdict needs one boolean of
each, which the job store copies out of `result.gate.passed` into the `gate_passed` column when
a job succeeds (migration 0003 filled it for older jobs), so a page of 200 jobs still moves a
few bytes per job."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select

from harvest_store.db import Database
from harvest_store.tables import jobs
from workers.jobs import Job, JobStatus


def gate_passed(db: Database, owner: str, listed: Sequence[Job]) -> dict[str, bool]:
    """job id -> the report's gate.passed, for the succeeded jobs among `listed` that have a
    gate (jobs without one are absent)."""
    ids = [j.id for j in listed if j.status is JobStatus.SUCCEEDED and j.payload.gate is not None]
    if not ids:
        return {}
    query = select(jobs.c.id, jobs.c.gate_passed).where(jobs.c.owner == owner, jobs.c.id.in_(ids))
    with db.read() as conn:
        return {row[0]: bool(row[1]) for row in conn.execute(query) if row[1] is not None}
