"""The job store's side of a sweep split into child tasks (workers.sweep): splitting a claimed
evaluation, reading its tasks, and settling it when its tasks change status. A base of
JobStore (workers.store), whose transitions call `_settle` in the same transaction."""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import Connection, and_, func, insert, select, update

from harvest_store.db import Database, epoch_now
from harvest_store.tables import jobs
from workers.jobs import Job, JobPayload
from workers.rows import (
    CANCELLED,
    FAILED,
    QUEUED,
    RELEASE_LEASE,
    RUNNING,
    cancel_where,
    held,
    job_of,
    new_row,
    sum_progress,
)


class SweepTasks:
    db: Database

    def fan_out(self, job_id: str, token: str, parts: list[JobPayload]) -> bool:
        """Split a claimed evaluation into child tasks, one per payload, queued in this order;
        the evaluation gives up its lease and waits for them (running, unleased: nothing
        reclaims it). The attempt does not count: it is the assembly's claim that does."""
        with self.db.write() as conn:
            parent = conn.execute(
                update(jobs)
                .where(held(job_id, token))
                .values(tasks=len(parts), attempts=jobs.c.attempts - 1, worker_id=None, progress=0.0, **RELEASE_LEASE)
                .returning(jobs.c.owner, jobs.c.max_attempts, jobs.c.policy_id)
            ).first()
            if parent is None:
                return False
            for part in parts:  # one by one: created_at is the database's clock, not a value
                conn.execute(insert(jobs).values(**new_row(parent.owner, part, parent.max_attempts), parent_id=job_id))
        return True

    def tasks_of(self, job_id: str) -> list[Job]:
        """A sweep's tasks in the order fan_out queued them (ids sort by creation)."""
        with self.db.read() as conn:
            rows = conn.execute(select(jobs).where(jobs.c.parent_id == job_id).order_by(jobs.c.id)).all()
        return [job_of(r) for r in rows]

    @staticmethod
    def _settle(conn: Connection, parent_ids: Iterable[str | None]) -> None:
        """After tasks changed status: each waiting sweep whose tasks are all done is queued
        again (to be assembled), failed when a task failed, or cancelled when its tasks were.
        A sweep failed or asked to cancel has its queued tasks cancelled; its running ones
        learn it through their heartbeat (JobStore.heartbeat), so that no transaction here
        waits on a running task's row.

        Locks, on PostgreSQL: a task's row, then its sweep's (FOR UPDATE below), never the other
        way round, so settles cannot deadlock; and the sweep's lock orders concurrent settles,
        so the last task to finish always sees every other one finished."""
        for parent_id in sorted({p for p in parent_ids if p is not None}):
            parent = conn.execute(
                select(jobs.c.status, jobs.c.cancel_requested, jobs.c.lease_token)
                .where(jobs.c.id == parent_id)
                .with_for_update()
            ).one()
            queued_tasks = and_(jobs.c.parent_id == parent_id, jobs.c.status == QUEUED)
            if parent.cancel_requested or parent.status == FAILED:
                conn.execute(cancel_where(queued_tasks))
            if parent.status != RUNNING or parent.lease_token is not None:
                continue  # finished already, or being assembled: nothing waits
            sum_progress(conn, parent_id)
            counts = dict(
                conn.execute(
                    select(jobs.c.status, func.count()).where(jobs.c.parent_id == parent_id).group_by(jobs.c.status)
                ).all()
            )
            this = jobs.c.id == parent_id
            if counts.get(FAILED):
                why = conn.execute(
                    select(jobs.c.error)
                    .where(jobs.c.parent_id == parent_id, jobs.c.status == FAILED)
                    .order_by(jobs.c.id)
                    .limit(1)
                ).scalar()
                conn.execute(
                    update(jobs)
                    .where(this)
                    .values(status=FAILED, error=f"a task of this sweep failed: {why}", finished_at=epoch_now())
                )
                conn.execute(cancel_where(queued_tasks))
            elif counts.get(QUEUED) or counts.get(RUNNING):
                continue
            elif counts.get(CANCELLED):
                conn.execute(
                    update(jobs)
                    .where(this)
                    .values(status=CANCELLED, error="cancelled on request", finished_at=epoch_now())
                )
            else:
                conn.execute(update(jobs).where(this).values(status=QUEUED))
