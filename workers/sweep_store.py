"""The job store's side of a sweep split into child tasks (workers.sweep): splitting a claimed
evaluation and reading its tasks (SweepTasks, which JobStore holds as `store.sweeps`), and
settling a sweep when its tasks change status (`settle`, which JobStore's transitions run in
their own transaction)."""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import Connection, and_, func, insert, select

from harvest_store.db import Database
from harvest_store.tables import jobs
from workers.jobs import Job, JobPayload
from workers.rows import CANCELLED, FAILED, QUEUED, RUNNING, job_of, new_row, sum_progress
from workers.transitions import cancel_where, split_into_tasks, sweep_cancelled, sweep_failed, sweep_ready


class SweepTasks:
    """A sweep's child tasks on the queue's database.

    Args:
        db: the database of the job store that holds this (workers.store.JobStore.sweeps).
    """

    def __init__(self, db: Database) -> None:
        self.db = db

    def fan_out(self, job_id: str, token: str, parts: list[JobPayload]) -> bool:
        """Split a claimed evaluation into child tasks, one per payload, queued in this order;
        the evaluation gives up its lease and waits for them (running, unleased: nothing
        reclaims it).

        Args:
            job_id: the claimed evaluation.
            token: the lease token of its claim.
            parts: one payload per task.

        Returns:
            False when the claim no longer holds the lease (nothing is split), True otherwise.
        """
        with self.db.write() as conn:
            parent = conn.execute(split_into_tasks(job_id, token, len(parts))).first()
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


def settle(conn: Connection, parent_ids: Iterable[str | None]) -> None:
    """After tasks changed status: each waiting sweep whose tasks are all done is queued
    again (to be assembled), failed when a task failed, or cancelled when its tasks were.
    A sweep failed or asked to cancel has its queued tasks cancelled; its running ones
    learn it through their heartbeat (JobStore.heartbeat), so that no transaction here
    waits on a running task's row.

    Locks, on PostgreSQL: a task's row, then its sweep's (FOR UPDATE below), never the other
    way round, so settles cannot deadlock; and the sweep's lock orders concurrent settles,
    so the last task to finish always sees every other one finished.

    Args:
        conn: the transaction in which the tasks changed.
        parent_ids: the changed tasks' parent ids (None for a job that is no task: skipped).
    """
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
        if counts.get(FAILED):
            why = conn.execute(
                select(jobs.c.error)
                .where(jobs.c.parent_id == parent_id, jobs.c.status == FAILED)
                .order_by(jobs.c.id)
                .limit(1)
            ).scalar()
            conn.execute(sweep_failed(parent_id, why))
            conn.execute(cancel_where(queued_tasks))
        elif counts.get(QUEUED) or counts.get(RUNNING):
            continue
        elif counts.get(CANCELLED):
            conn.execute(sweep_cancelled(parent_id))
        else:
            conn.execute(sweep_ready(parent_id))
