"""The statements of the queue's transitions that JobStore (workers.store) builds once or shares:
the polled read of one job, the claim's choice of the next job, and the end of an attempt without
an outcome of its own.

Claims are fair across owners: the next job is the oldest queued one of the owner served least
recently (the owner whose latest claim came first in the order of claims, `claim_seq`;
never-served owners first), so one owner's flood of jobs takes turns with everyone else's
instead of running ahead of them.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    bindparam,
    case,
    false,
    func,
    select,
)

from harvest_store.db import epoch_now
from harvest_store.tables import jobs
from workers.rows import (
    CANCELLED,
    FAILED,
    QUEUED,
    RELEASE_LEASE,
    TOP_LEVEL,
    as_text,
)

# Built once (and compiled once, Database.fetch_one): polling a job is the hottest query, and
# building a statement costs more than SQLite takes to answer it. Its JSON columns come as text.
GET_JOB = as_text(select(jobs).where(jobs.c.owner == bindparam("owner"), jobs.c.id == bindparam("id"), TOP_LEVEL))
SERVED = jobs.alias("served")


def next_queued() -> Any:
    """The id of the job to claim next: of the owners with queued jobs, the one whose latest
    claim is oldest (never served: first; ties to the owner of the oldest queued job); of its
    jobs, the oldest (a sweep's tasks at their evaluation's place).

    The owner is chosen over groups, so the last-served lookup runs once per owner with queued
    jobs, not once per queued job. On PostgreSQL two claimers may choose the same owner; each
    then takes another of its jobs (SKIP LOCKED), or finds none and polls again."""
    fifo = func.coalesce(jobs.c.parent_id, jobs.c.id)
    last_served = select(func.max(SERVED.c.claim_seq)).where(SERVED.c.owner == jobs.c.owner).scalar_subquery()
    owner = (
        select(jobs.c.owner)
        .where(jobs.c.status == QUEUED)
        .group_by(jobs.c.owner)
        .order_by(func.coalesce(last_served, 0), func.min(fifo))
        .limit(1)
        .scalar_subquery()
    )
    return (
        select(jobs.c.id)
        .where(jobs.c.status == QUEUED, jobs.c.owner == owner)
        .order_by(fifo, jobs.c.id)
        .limit(1)
        .with_for_update(skip_locked=True)
        .scalar_subquery()
    )


def attempt_ended(*, counted: bool) -> dict[str, Any]:
    """The columns of a running job whose attempt ended without an outcome of its own (it
    crashed, its worker vanished, or gave it back): the one transition, composed of three
    rules, in this order: cancelled when a cancel was asked; failed when the attempt `counted`
    and was its last; else queued again. Unleased, with no worker, either way."""
    cancel = jobs.c.cancel_requested
    exhausted = (jobs.c.attempts >= jobs.c.max_attempts) if counted else false()
    return {
        "status": case((cancel, CANCELLED), (exhausted, FAILED), else_=QUEUED),
        "finished_at": case((cancel | exhausted, epoch_now()), else_=None),
        "worker_id": None,
        **RELEASE_LEASE,
    }
