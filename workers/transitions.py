"""The job's state transitions, one named statement each, and the reads the queue builds once.
JobStore (workers.store) and SweepTasks (workers.sweep_store) execute them, in their
transactions; every write to a running attempt is fenced by its lease (workers.rows.held).

    queued  --claim_next-->         running
    running --record_outcome-->     succeeded | failed | cancelled
    running --end_attempt-->        cancelled | failed | queued   (crashed, lost, given back)
    running --renew_lease-->        running (its lease extended)
    queued | running --cancel_where--> cancelled | running flagged to stop
    running --split_into_tasks-->   running, unleased: a sweep waiting for its tasks
    waiting --sweep_failed | sweep_cancelled | sweep_ready--> failed | cancelled | queued

Claims are fair across owners: the next job is the oldest queued one of the owner served least
recently (the owner whose latest claim came first in the order of claims, `claim_seq`;
never-served owners first), so one owner's flood of jobs takes turns with everyone else's
instead of running ahead of them.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Update, bindparam, case, false, func, select, update

from harvest_store.db import epoch_now
from harvest_store.tables import jobs
from workers.rows import CANCELLED, FAILED, QUEUED, RELEASE_LEASE, RUNNING, TOP_LEVEL, UNFINISHED, as_text, held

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


def claim_next(worker_id: str, token: str, lease_seconds: float) -> Update:
    """queued -> running: the next job (next_queued) under a new lease, its attempt counted. A
    split sweep claimed to be assembled keeps its start time and progress."""
    split = jobs.c.tasks.is_not(None)
    return (
        update(jobs)
        .where(jobs.c.id == next_queued(), jobs.c.status == QUEUED)
        .values(
            status=RUNNING,
            attempts=jobs.c.attempts + 1,
            lease_token=token,
            lease_expires_at=epoch_now() + lease_seconds,
            worker_id=worker_id,
            claim_seq=select(func.coalesce(func.max(SERVED.c.claim_seq), 0) + 1).scalar_subquery(),
            started_at=case((split, jobs.c.started_at), else_=epoch_now()),
            progress=case((split, jobs.c.progress), else_=0.0),
        )
        .returning(*jobs.c)
    )


def renew_lease(job_id: str, token: str, lease_seconds: float) -> Update:
    """running -> running, its lease extended, if this attempt still holds it."""
    return (
        update(jobs)
        .where(held(job_id, token))
        .values(lease_expires_at=epoch_now() + lease_seconds)
        .returning(jobs.c.cancel_requested, jobs.c.parent_id)
    )


def record_progress(job_id: str, token: str, fraction: float) -> Update:
    """The attempt's progress, if it still holds the lease."""
    return update(jobs).where(held(job_id, token)).values(progress=fraction).returning(jobs.c.parent_id)


def record_outcome(job_id: str, token: str, outcome: dict[str, Any]) -> Update:
    """running -> the terminal status in `outcome` (with its result or error columns), if this
    attempt still holds the lease; the lease released."""
    return update(jobs).where(held(job_id, token)).values(**outcome, **RELEASE_LEASE).returning(jobs.c.parent_id)


def end_attempt(which: Any, *, counted: bool, **columns: Any) -> Update:
    """running -> cancelled | failed | queued, for the attempts `which` selects that ended
    without an outcome of their own (crashed, lost their worker, given back): the one rule, in
    this order: cancelled when a cancel was asked; failed when the attempt `counted` and was its
    last; else queued again. Unleased, with no worker, either way; `columns` are also set (an
    error, the attempt given back)."""
    cancel = jobs.c.cancel_requested
    exhausted = (jobs.c.attempts >= jobs.c.max_attempts) if counted else false()
    return (
        update(jobs)
        .where(which)
        .values(
            status=case((cancel, CANCELLED), (exhausted, FAILED), else_=QUEUED),
            finished_at=case((cancel | exhausted, epoch_now()), else_=None),
            worker_id=None,
            **RELEASE_LEASE,
            **columns,
        )
        .returning(jobs.c.status, jobs.c.parent_id)
    )


def cancel_where(which: Any) -> Update:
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


def split_into_tasks(job_id: str, token: str, tasks: int) -> Update:
    """running -> waiting (running, unleased, with no worker) for `tasks` child tasks. The
    attempt does not count: it is the assembly's claim that does."""
    return (
        update(jobs)
        .where(held(job_id, token))
        .values(tasks=tasks, attempts=jobs.c.attempts - 1, worker_id=None, progress=0.0, **RELEASE_LEASE)
        .returning(jobs.c.owner, jobs.c.max_attempts, jobs.c.policy_id)
    )


def sweep_failed(sweep_id: str, why: str) -> Update:
    """waiting -> failed: a task of the sweep failed, for reason `why`."""
    return (
        update(jobs)
        .where(jobs.c.id == sweep_id)
        .values(status=FAILED, error=f"a task of this sweep failed: {why}", finished_at=epoch_now())
    )


def sweep_cancelled(sweep_id: str) -> Update:
    """waiting -> cancelled: its tasks were cancelled."""
    return (
        update(jobs)
        .where(jobs.c.id == sweep_id)
        .values(status=CANCELLED, error="cancelled on request", finished_at=epoch_now())
    )


def sweep_ready(sweep_id: str) -> Update:
    """waiting -> queued: every task succeeded; the sweep is claimed again to be assembled."""
    return update(jobs).where(jobs.c.id == sweep_id).values(status=QUEUED)
