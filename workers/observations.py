"""What the job store tells about itself rather than about one job: the worker registry
(/readyz; WorkerRegistry, held by JobStore as `store.registry`) and the queue's metrics
(QueueMetrics, `store.metrics`). A sweep's tasks are counted with the jobs that ran, not as
evaluations."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import case, delete, func, insert, select, update

from harvest_store.db import Database, epoch_now
from harvest_store.tables import jobs, worker_heartbeats
from workers.jobs import JobStatus
from workers.rows import TOP_LEVEL


@dataclass(frozen=True, slots=True)
class JobTotals:
    attempts: int
    reclaims: int
    gate_verdicts: dict[str, int]


class WorkerRegistry:
    """The workers that beat on the queue's database (each process its own id).

    Args:
        db: the job store's database.
    """

    def __init__(self, db: Database) -> None:
        self.db = db

    def beat(self, worker_id: str, *, hostname: str, pid: int, current_job: str | None) -> None:
        with self.db.write() as conn:
            updated = conn.execute(
                update(worker_heartbeats)
                .where(worker_heartbeats.c.id == worker_id)
                .values(heartbeat_at=epoch_now(), current_job=current_job)
            ).rowcount
            if not updated:  # the write lock (SQLite) or the unique id (PostgreSQL) makes this safe
                conn.execute(
                    insert(worker_heartbeats).values(
                        id=worker_id,
                        hostname=hostname,
                        pid=pid,
                        started_at=epoch_now(),
                        heartbeat_at=epoch_now(),
                        current_job=current_job,
                    )
                )

    def gone(self, worker_id: str) -> None:
        with self.db.write() as conn:
            conn.execute(delete(worker_heartbeats).where(worker_heartbeats.c.id == worker_id))

    def live(self, within_seconds: float) -> int:
        with self.db.read() as conn:
            return conn.execute(
                select(func.count())
                .select_from(worker_heartbeats)
                .where(worker_heartbeats.c.heartbeat_at >= epoch_now() - within_seconds)
            ).scalar_one()


class QueueMetrics:
    """The queue's figures for /metrics (service.metrics).

    Args:
        db: the job store's database.
    """

    def __init__(self, db: Database) -> None:
        self.db = db

    def counts_by_status(self) -> dict[str, int]:
        with self.db.read() as conn:
            rows = conn.execute(select(jobs.c.status, func.count()).where(TOP_LEVEL).group_by(jobs.c.status)).all()
        counts = {s.value: 0 for s in JobStatus}
        counts.update({status: n for status, n in rows})
        return counts

    def totals(self) -> JobTotals:
        """Attempts and reclaims over all jobs, and succeeded jobs by gate verdict."""
        with self.db.read() as conn:
            attempts, reclaims = conn.execute(
                select(func.coalesce(func.sum(jobs.c.attempts), 0), func.coalesce(func.sum(jobs.c.reclaims), 0))
            ).one()
            rows = conn.execute(
                select(jobs.c.gate_passed, func.count())
                .where(jobs.c.status == JobStatus.SUCCEEDED.value, TOP_LEVEL)
                .group_by(jobs.c.gate_passed)
            ).all()
        verdicts = {"passed": 0, "failed": 0, "none": 0}
        for passed, n in rows:
            verdicts["none" if passed is None else "passed" if passed else "failed"] += n
        return JobTotals(int(attempts), int(reclaims), verdicts)

    def duration_histogram(self, buckets: tuple[float, ...]) -> dict[str, tuple[list[int], float, int]]:
        """Per final status: cumulative counts at each bucket bound, sum and count of the run
        time (finished_at - started_at, the last attempt) of finished jobs."""
        duration = jobs.c.finished_at - jobs.c.started_at
        columns = [func.sum(case((duration <= b, 1), else_=0)) for b in buckets]
        query = (
            select(jobs.c.status, func.count(), func.coalesce(func.sum(duration), 0.0), *columns)
            .where(jobs.c.finished_at.is_not(None), jobs.c.started_at.is_not(None), TOP_LEVEL)
            .group_by(jobs.c.status)
        )
        with self.db.read() as conn:
            rows = conn.execute(query).all()
        return {r[0]: ([int(c or 0) for c in r[3:]], float(r[2]), int(r[1])) for r in rows}
