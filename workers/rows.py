"""The job row in SQL: the status values, the mapper from a row to a Job (derived from Job's
fields), and the statements that several of the store's transitions share (workers.store,
workers.sweep_store)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Any

from sqlalchemy import Connection, Row, and_, case, func, select, update

from workers.db import epoch_now
from workers.jobs import Job, JobPayload, JobStatus, new_job_id
from workers.tables import jobs

# The status column's values, as the SQL compares them.
QUEUED, RUNNING = JobStatus.QUEUED.value, JobStatus.RUNNING.value
SUCCEEDED, FAILED, CANCELLED = JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value
UNFINISHED = (QUEUED, RUNNING)


# The mapper, derived from Job's fields: a column is taken as it is unless it needs decoding.
_DECODE: dict[str, Callable[[Any], Any]] = {
    "status": JobStatus,
    "payload": JobPayload.model_validate,
    "cancel_requested": bool,
}
_JOB_FIELDS = tuple(f.name for f in fields(Job))


def job_of(row: Row[Any]) -> Job:
    m = row._mapping
    # A column a query left out (a list without the reports) reads as None.
    return Job(**{name: _DECODE.get(name, _as_is)(m[name]) if name in m else None for name in _JOB_FIELDS})


def _as_is(value: Any) -> Any:
    return value


def new_row(owner: str, payload: JobPayload, max_attempts: int) -> dict[str, Any]:
    return {
        "id": new_job_id(),
        "owner": owner,
        "status": QUEUED,
        "payload": payload.model_dump(mode="json"),
        "policy_id": payload.policy_id,  # copied out of payload for the list filter
        "progress": 0.0,
        "attempts": 0,
        "max_attempts": max_attempts,
        "cancel_requested": False,
        "created_at": epoch_now(),
    }


def cancel_where(which: Any) -> Any:
    """Cancel the jobs `which` selects: queued ones at once, running ones flagged for their
    worker; finished ones stay as they are. (Right-hand sides see each row as it was.)"""
    queued = jobs.c.status == QUEUED
    return (
        update(jobs)
        .where(which)
        .values(
            status=case((queued, CANCELLED), else_=jobs.c.status),
            cancel_requested=case((jobs.c.status.in_(UNFINISHED), True), else_=jobs.c.cancel_requested),
            finished_at=case((queued, epoch_now()), else_=jobs.c.finished_at),
        )
    )


CHILD = jobs.alias("child")


def sum_progress(conn: Connection, parent_id: str) -> None:
    """A waiting sweep's progress: the mean of its tasks'."""
    total = select(func.coalesce(func.sum(CHILD.c.progress), 0.0)).where(CHILD.c.parent_id == jobs.c.id).scalar_subquery()
    conn.execute(
        update(jobs)
        .where(jobs.c.id == parent_id, jobs.c.status == RUNNING, jobs.c.lease_token.is_(None))
        .values(progress=total / jobs.c.tasks)
    )


def held(job_id: str, token: str) -> Any:
    """The fence: this attempt's token on a job that is still running."""
    return and_(jobs.c.id == job_id, jobs.c.lease_token == token, jobs.c.status == RUNNING)


RELEASE_LEASE = {"lease_token": None, "lease_expires_at": None}
TOP_LEVEL = jobs.c.parent_id.is_(None)  # evaluations, as the API shows them (not their tasks)
