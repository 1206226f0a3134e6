"""All of the queue's SQL, in one place.

A job moves queued -> running -> succeeded | failed | cancelled, or back to queued when its
worker disappears or gives it back. Every write a worker makes for a running job names the
lease token it got when it claimed the job; a worker that lost its lease (it stalled, the job
was reclaimed and handed to another) therefore cannot overwrite the new holder's work.

SQLite and PostgreSQL share every statement but one difference: the claim's inner SELECT is
`FOR UPDATE SKIP LOCKED` on PostgreSQL (concurrent claimers pass over each other's rows), while
SQLite, which has no row locks, serialises claimers through BEGIN IMMEDIATE (Database.write);
SQLAlchemy drops the FOR UPDATE clause when compiling for SQLite.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import (
    Row,
    String,
    and_,
    bindparam,
    case,
    cast,
    delete,
    func,
    insert,
    literal,
    select,
    update,
)
from sqlalchemy.exc import IntegrityError

from workers.db import Database, epoch_now
from workers.jobs import Claim, Job, JobPayload, JobStatus, new_job_id
from workers.tables import jobs, worker_heartbeats

Q, R = JobStatus.QUEUED.value, JobStatus.RUNNING.value
OK, FAIL, CXL = JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value


@dataclass(frozen=True, slots=True)
class Lease:
    """What a heartbeat learns: whether the lease is still ours, and whether to stop."""

    held: bool
    cancel_requested: bool


@dataclass(frozen=True, slots=True)
class JobTotals:
    attempts: int
    reclaims: int
    gate_verdicts: dict[str, int]


def _job(row: Row[Any]) -> Job:
    m = row._mapping
    return Job(
        id=m["id"],
        owner=m["owner"],
        status=JobStatus(m["status"]),
        payload=JobPayload.model_validate(m["payload"]),
        progress=m["progress"],
        result=m.get("result"),  # absent when a list left it out
        error=m["error"],
        attempts=m["attempts"],
        max_attempts=m["max_attempts"],
        cancel_requested=bool(m["cancel_requested"]),
        idempotency_key=m["idempotency_key"],
        request_sha256=m["request_sha256"],
        worker_id=m["worker_id"],
        created_at=m["created_at"],
        started_at=m["started_at"],
        finished_at=m["finished_at"],
        estimated_seconds=m.get("estimated_seconds"),
    )


def _held(job_id: str, token: str) -> Any:
    """The fence: this attempt's token on a job that is still running."""
    return and_(jobs.c.id == job_id, jobs.c.lease_token == token, jobs.c.status == R)


_RELEASE_LEASE = {"lease_token": None, "lease_expires_at": None}
# Built once: polling a job is the hottest query, and building a statement costs more than
# SQLite takes to answer it.
_GET = select(jobs).where(jobs.c.owner == bindparam("owner"), jobs.c.id == bindparam("id"))


class JobStore:
    def __init__(self, db: Database) -> None:
        self.db = db

    # -- the API side --------------------------------------------------------------------

    def enqueue(
        self,
        *,
        owner: str,
        payload: JobPayload,
        max_attempts: int = 3,
        idempotency_key: str | None = None,
        request_sha256: str | None = None,
        estimated_seconds: float | None = None,
    ) -> tuple[Job, bool]:
        """Insert a queued job; with an idempotency key, return (the existing job, False) when
        this owner already used the key. The caller compares request_sha256 to tell a retry
        from a conflicting reuse."""
        for _ in range(2):
            try:
                with self.db.write() as conn:
                    if idempotency_key is not None:
                        found = conn.execute(
                            select(jobs).where(jobs.c.owner == owner, jobs.c.idempotency_key == idempotency_key)
                        ).first()
                        if found is not None:
                            return _job(found), False
                    row = conn.execute(
                        insert(jobs)
                        .values(
                            id=new_job_id(),
                            owner=owner,
                            status=Q,
                            payload=payload.model_dump(mode="json"),
                            policy_id=payload.policy_id,
                            idempotency_key=idempotency_key,
                            request_sha256=request_sha256,
                            progress=0.0,
                            attempts=0,
                            max_attempts=max_attempts,
                            cancel_requested=False,
                            created_at=epoch_now(),
                            estimated_seconds=estimated_seconds,
                        )
                        .returning(*jobs.c)
                    ).one()
                    return _job(row), True
            except IntegrityError:
                # PostgreSQL: a concurrent request with the same key won the insert; the loop's
                # second pass finds its row. (SQLite serialises writers, so cannot get here.)
                if idempotency_key is None:
                    raise
        raise RuntimeError("idempotency key conflict did not resolve")  # pragma: no cover

    def get(self, owner: str, job_id: str) -> Job | None:
        with self.db.read() as conn:
            row = conn.execute(_GET, {"owner": owner, "id": job_id}).first()
        return None if row is None else _job(row)

    def list(
        self,
        owner: str,
        *,
        status: JobStatus | None = None,
        policy_id: str | None = None,
        before: str | None = None,
        limit: int = 50,
        with_result: bool = True,
    ) -> list[Job]:
        """Newest first; `before` is the last id of the previous page (ids sort by time).
        with_result=False leaves the reports (large) in the database: every job's `result`
        is then None, whatever its status."""
        query = select(*(c for c in jobs.c if with_result or c is not jobs.c.result)).where(jobs.c.owner == owner)
        if status is not None:
            query = query.where(jobs.c.status == status.value)
        if policy_id is not None:
            query = query.where(jobs.c.policy_id == policy_id)
        if before is not None:
            query = query.where(jobs.c.id < before)
        with self.db.read() as conn:
            rows = conn.execute(query.order_by(jobs.c.id.desc()).limit(limit)).all()
        return [_job(r) for r in rows]

    def request_cancel(self, owner: str, job_id: str) -> Job | None:
        """A queued job is cancelled at once; a running one is flagged, and its worker, which
        polls the flag through its heartbeat, stops it. Finished jobs are left as they are."""
        queued = jobs.c.status == Q
        with self.db.write() as conn:
            row = conn.execute(
                update(jobs)
                .where(jobs.c.owner == owner, jobs.c.id == job_id)
                .values(
                    # Right-hand sides all see the row as it was before this UPDATE.
                    status=case((queued, CXL), else_=jobs.c.status),
                    cancel_requested=case((jobs.c.status.in_([Q, R]), True), else_=jobs.c.cancel_requested),
                    finished_at=case((queued, epoch_now()), else_=jobs.c.finished_at),
                )
                .returning(*jobs.c)
            ).first()
        return None if row is None else _job(row)

    # -- the worker side -------------------------------------------------------------------

    def claim(self, worker_id: str, lease_seconds: float) -> Claim | None:
        """Atomically take the oldest queued job, or None when there is none."""
        # A cheap read first: idle workers polling must not queue up on SQLite's write lock.
        with self.db.read() as conn:
            if conn.execute(select(jobs.c.id).where(jobs.c.status == Q).limit(1)).first() is None:
                return None
        token = secrets.token_hex(16)
        oldest = (
            select(jobs.c.id)
            .where(jobs.c.status == Q)
            .order_by(jobs.c.id)
            .limit(1)
            .with_for_update(skip_locked=True)
            .scalar_subquery()
        )
        with self.db.write() as conn:
            row = conn.execute(
                update(jobs)
                .where(jobs.c.id == oldest, jobs.c.status == Q)
                .values(
                    status=R,
                    attempts=jobs.c.attempts + 1,
                    lease_token=token,
                    lease_expires_at=epoch_now() + lease_seconds,
                    worker_id=worker_id,
                    started_at=epoch_now(),
                    progress=0.0,
                )
                .returning(*jobs.c)
            ).first()
        return None if row is None else Claim(job=_job(row), lease_token=token)

    def heartbeat(self, job_id: str, token: str, lease_seconds: float) -> Lease:
        """Renew the lease; a lost lease means another attempt owns the job now."""
        with self.db.write() as conn:
            row = conn.execute(
                update(jobs)
                .where(_held(job_id, token))
                .values(lease_expires_at=epoch_now() + lease_seconds)
                .returning(jobs.c.cancel_requested)
            ).first()
        return Lease(held=False, cancel_requested=False) if row is None else Lease(True, bool(row[0]))

    def set_progress(self, job_id: str, token: str, fraction: float) -> bool:
        fraction = min(1.0, max(0.0, float(fraction)))
        with self.db.write() as conn:
            return conn.execute(update(jobs).where(_held(job_id, token)).values(progress=fraction)).rowcount == 1

    def finish(
        self,
        job_id: str,
        token: str,
        status: JobStatus,
        *,
        result: dict[str, Any] | None = None,
        error: str | None = None,
    ) -> bool:
        """Write the outcome if this attempt still holds the lease; False when it lost it."""
        if not status.terminal:
            raise ValueError(f"finish needs a terminal status, not {status}")
        values: dict[str, Any] = {"status": status.value, "result": result, "error": error, "finished_at": epoch_now()}
        gate = (result or {}).get("gate")
        values["gate_passed"] = bool(gate["passed"]) if isinstance(gate, dict) and "passed" in gate else None
        if status is JobStatus.SUCCEEDED:
            values["progress"] = 1.0
        with self.db.write() as conn:
            return conn.execute(update(jobs).where(_held(job_id, token)).values(**values, **_RELEASE_LEASE)).rowcount == 1

    def retry_or_fail(self, job_id: str, token: str, error: str) -> JobStatus | None:
        """An attempt failed for a reason that may not recur: queue it again, or fail it once it
        has used max_attempts. None when the lease was already lost."""
        exhausted = jobs.c.attempts >= jobs.c.max_attempts
        with self.db.write() as conn:
            row = conn.execute(
                update(jobs)
                .where(_held(job_id, token))
                .values(
                    status=case((jobs.c.cancel_requested, CXL), (exhausted, FAIL), else_=Q),
                    finished_at=case((jobs.c.cancel_requested | exhausted, epoch_now()), else_=None),
                    error=error,
                    worker_id=None,
                    **_RELEASE_LEASE,
                )
                .returning(jobs.c.status)
            ).first()
        return None if row is None else JobStatus(row[0])

    def release(self, job_id: str, token: str) -> bool:
        """Give a job back unfinished (the worker is shutting down): the attempt does not count."""
        with self.db.write() as conn:
            return (
                conn.execute(
                    update(jobs)
                    .where(_held(job_id, token))
                    .values(
                        status=case((jobs.c.cancel_requested, CXL), else_=Q),
                        finished_at=case((jobs.c.cancel_requested, epoch_now()), else_=None),
                        attempts=jobs.c.attempts - 1,
                        worker_id=None,
                        **_RELEASE_LEASE,
                    )
                ).rowcount
                == 1
            )

    def reclaim_expired(self) -> int:
        """Running jobs whose lease lapsed (their worker died or hung): queue them again, or
        fail them when that was their last attempt, or cancel them when that was asked."""
        expired = and_(jobs.c.status == R, jobs.c.lease_expires_at < epoch_now())
        with self.db.read() as conn:
            if conn.execute(select(jobs.c.id).where(expired).limit(1)).first() is None:
                return 0
        return self._reclaim(expired, "lease expired")

    def release_dead_worker(self, worker_id: str, why: str) -> int:
        """The jobs of a worker known to be dead (its supervisor saw it exit), reclaimed at once
        instead of a lease later. Fenced like a lease: only the attempts that worker holds
        (worker ids are unique per process), so a job another worker has claimed since is
        left alone."""
        return self._reclaim(and_(jobs.c.status == R, jobs.c.worker_id == worker_id), why)

    def _reclaim(self, lost_attempts: Any, why: str) -> int:
        exhausted = jobs.c.attempts >= jobs.c.max_attempts
        lost = literal("attempt ") + cast(jobs.c.attempts, String) + literal(f" lost its worker ({why})")
        with self.db.write() as conn:
            return conn.execute(
                update(jobs)
                .where(lost_attempts)
                .values(
                    status=case((jobs.c.cancel_requested, CXL), (exhausted, FAIL), else_=Q),
                    finished_at=case((jobs.c.cancel_requested | exhausted, epoch_now()), else_=None),
                    error=case((jobs.c.cancel_requested, jobs.c.error), else_=lost),
                    reclaims=jobs.c.reclaims + 1,
                    worker_id=None,
                    **_RELEASE_LEASE,
                )
            ).rowcount

    # -- the worker registry (for /readyz) ------------------------------------------------

    def worker_beat(self, worker_id: str, *, hostname: str, pid: int, current_job: str | None) -> None:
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

    def worker_gone(self, worker_id: str) -> None:
        with self.db.write() as conn:
            conn.execute(delete(worker_heartbeats).where(worker_heartbeats.c.id == worker_id))

    def live_workers(self, within_seconds: float) -> int:
        with self.db.read() as conn:
            return conn.execute(
                select(func.count())
                .select_from(worker_heartbeats)
                .where(worker_heartbeats.c.heartbeat_at >= epoch_now() - within_seconds)
            ).scalar_one()

    # -- metrics -------------------------------------------------------------------------

    def counts_by_status(self) -> dict[str, int]:
        with self.db.read() as conn:
            rows = conn.execute(select(jobs.c.status, func.count()).group_by(jobs.c.status)).all()
        counts = {s.value: 0 for s in JobStatus}
        counts.update({status: n for status, n in rows})
        return counts

    def totals(self) -> JobTotals:
        """Attempts and reclaims over all jobs, and succeeded jobs by gate verdict."""
        with self.db.read() as conn:
            attempts, reclaims = conn.execute(
                select(func.coalesce(func.sum(jobs.c.attempts), 0), func.coalesce(func.sum(jobs.c.reclaims), 0))
            ).one()
            rows = conn.execute(select(jobs.c.gate_passed, func.count()).where(jobs.c.status == OK).group_by(jobs.c.gate_passed)).all()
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
            .where(jobs.c.finished_at.is_not(None), jobs.c.started_at.is_not(None))
            .group_by(jobs.c.status)
        )
        with self.db.read() as conn:
            rows = conn.execute(query).all()
        return {r[0]: ([int(c or 0) for c in r[3:]], float(r[2]), int(r[1])) for r in rows}
