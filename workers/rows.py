"""The job row in SQL: the status values, the mapper from a row to a Job (derived from Job's
fields), a new row, the fence every write to a running attempt names (`held`), and a sweep's
progress; the transitions themselves are in workers.transitions."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Mapping
from dataclasses import fields
from typing import Any

from sqlalchemy import JSON, Connection, Row, Select, Text, and_, cast, func, select, update

from harvest_store.db import epoch_now
from harvest_store.ids import new_job_id
from harvest_store.tables import jobs
from workers.jobs import Job, JobPayload, JobStatus

# The status column's values, as the SQL compares them.
QUEUED, RUNNING = JobStatus.QUEUED.value, JobStatus.RUNNING.value
SUCCEEDED, FAILED, CANCELLED = JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value
UNFINISHED = (QUEUED, RUNNING)


# The mapper, derived from Job's fields: a column is taken as it is unless it needs decoding.
_DECODE: dict[str, Callable[[Any], Any]] = {
    "status": JobStatus,
    "payload": JobPayload.model_validate,
    "cancel_requested": bool,
    "gate_passed": lambda value: None if value is None else bool(value),  # sqlite3: 0 or 1
}
_JOB_FIELDS = tuple(f.name for f in fields(Job))


def job_of(row: Row[Any]) -> Job:
    return job_from(row._mapping)


def job_from(m: Mapping[str, Any], decode: Mapping[str, Callable[[Any], Any]] = _DECODE) -> Job:
    # A column a query left out (a list without the reports) reads as None.
    return Job(**{name: decode.get(name, _as_is)(m[name]) if name in m else None for name in _JOB_FIELDS})


# The same row read through the driver's cursor (JobStore.get, the most polled read), where
# SQLAlchemy's types do not decode: the JSON columns are selected as text (`as_text`; psycopg
# would otherwise decode them its own way, sqlite3 not at all), so both drivers give a str.
JSON_COLUMNS = frozenset(c.name for c in jobs.c if isinstance(c.type, JSON))
TEXT_DECODE: dict[str, Callable[[Any], Any]] = {
    **_DECODE,
    "payload": JobPayload.model_validate_json,
    "result": lambda text: None if text is None else json.loads(text),
}


class DecodedJobs:
    """`job_from(row, TEXT_DECODE)`, kept for the last `size` rows by their values: a job polled
    while it waits, or after it ended, reads back the same row every time, and decoding it (the
    payload validated from its text) cost more than reading it (docs/benchmarks.md, API). A row
    that differs in any column is decoded afresh; one whose decoding raises is not kept, nor a
    running job's (its heartbeat and progress change the row between polls). The Job handed
    back is shared by every reader of that row: Job is frozen, and its payload is read, never
    written."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._jobs: dict[tuple[Any, ...], Job] = {}
        self._lock = threading.Lock()  # the API reads on its event loop and in its threadpool

    def job(self, row: Mapping[str, Any]) -> Job:
        key = tuple(row.items())
        try:
            found = self._jobs.get(key)
        except TypeError:  # a value a driver gave that cannot be a key
            return job_from(row, TEXT_DECODE)
        if found is not None:
            return found
        job = job_from(row, TEXT_DECODE)
        if job.status is not JobStatus.RUNNING:
            with self._lock:
                while len(self._jobs) >= self.size:
                    del self._jobs[next(iter(self._jobs))]  # the oldest kept first
                self._jobs[key] = job
        return job


def as_text(query: Select[Any]) -> Select[Any]:
    """`query` with its JSON columns selected as their text (under their own names)."""
    return query.with_only_columns(
        *(cast(c, Text).label(c.name) if c.name in JSON_COLUMNS else c for c in query.selected_columns)
    )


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


CHILD = jobs.alias("child")


def sum_progress(conn: Connection, parent_id: str) -> None:
    """A waiting sweep's progress: the mean of its tasks'."""
    total = (
        select(func.coalesce(func.sum(CHILD.c.progress), 0.0)).where(CHILD.c.parent_id == jobs.c.id).scalar_subquery()
    )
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
