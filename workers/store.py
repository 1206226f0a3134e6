"""The queue's SQL: the job's life here; the row's mapper and shared statements in workers.rows,
the claim's choice (fair across owners) and the end of an attempt in workers.transitions, sweep
tasks in workers.sweep_store, the worker registry and metrics in workers.observations.

A job moves queued -> running -> succeeded | failed | cancelled, or back to queued when its
worker disappears or gives it back. Every write a worker makes for a running job names the
lease token it got when it claimed the job; a worker that lost its lease (it stalled, the job
was reclaimed and handed to another) therefore cannot overwrite the new holder's work.

A sweep (an evaluation of many conditions) may be split into child tasks (`sweeps.fan_out`),
which are jobs like any other (claimed, leased, fenced, reclaimed); the evaluation waits,
running and unleased, until the last task settles it (`workers.sweep_store.settle`): queued
again to be assembled when all succeeded, failed when one failed, cancelled when they were.

SQLite and PostgreSQL share every statement but two differences: the claim's inner SELECT is
`FOR UPDATE SKIP LOCKED` on PostgreSQL (concurrent claimers pass over each other's rows), while
SQLite, which has no row locks, serialises claimers through BEGIN IMMEDIATE (Database.write);
SQLAlchemy drops the FOR UPDATE clause when compiling for SQLite. And the per-owner quota
takes a transaction-scoped advisory lock on PostgreSQL, so that concurrent submissions of one
owner are counted one after another (SQLite's write lock does that already).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import (
    Connection,
    String,
    and_,
    case,
    cast,
    func,
    insert,
    literal,
    or_,
    select,
)
from sqlalchemy.exc import IntegrityError

from harvest_store.db import Database, JSONText, epoch_now
from harvest_store.tables import jobs
from workers.jobs import Claim, Job, JobPayload, JobStatus, ReportText
from workers.observations import JobTotals, QueueMetrics, WorkerRegistry
from workers.rows import (
    CANCELLED,
    FAILED,
    QUEUED,
    RUNNING,
    TEXT_DECODE,
    TOP_LEVEL,
    UNFINISHED,
    DecodedJobs,
    held,
    job_from,
    job_of,
    new_row,
    sum_progress,
)
from workers.sweep_store import SweepTasks, settle
from workers.transitions import (
    GET_JOB,
    cancel_where,
    claim_next,
    end_attempt,
    record_outcome,
    record_progress,
    renew_lease,
)

__all__ = ["JobStore", "JobTotals", "Lease", "QuotaExceeded"]


@dataclass(frozen=True, slots=True)
class Lease:
    """What a heartbeat learns: whether the lease is still ours, and whether to stop."""

    held: bool
    cancel_requested: bool


class QuotaExceeded(Exception):
    """An owner already has `limit` unfinished evaluations (HARVEST_MAX_PENDING_JOBS_PER_OWNER)."""

    def __init__(self, pending: int, limit: int) -> None:
        super().__init__(f"{pending} evaluations of this API key are queued or running, the most this server allows")
        self.pending = pending
        self.limit = limit


class JobStore:
    """The job queue on one database: the API enqueues, reads and cancels jobs; workers claim
    them under a lease, renew it, and finish, retry or release them (see the module's
    docstring for the rules).

    The store holds its collaborators on the same database: `registry` (the workers alive,
    workers.observations.WorkerRegistry), `metrics` (the queue's figures, QueueMetrics) and
    `sweeps` (a sweep's child tasks, workers.sweep_store.SweepTasks). Each transition is one
    named statement of workers.transitions.

    Args:
        db: the shared database (harvest_store.db.Database), migrated (`harvest migrate`).

    Example:
        >>> import tempfile
        >>> from harvest_store.db import Database
        >>> from harvest_store.tables import metadata
        >>> from workers.jobs import JobPayload, JobStatus
        >>> from workers.store import JobStore
        >>> db = Database(f"sqlite:///{tempfile.mkdtemp()}/jobs.db")
        >>> metadata.create_all(db.engine)  # what `harvest migrate` does, without Alembic
        >>> store = JobStore(db)
        >>> payload = JobPayload(
        ...     scenario={}, scenario_ref="preset:paper-4-targets", scenario_sha256="0" * 64,
        ...     policy_id="po_example", policy_sha256="0" * 64, episodes=10, seed=0,
        ... )
        >>> job, created = store.enqueue(owner="key_a", payload=payload)
        >>> job.status, created
        (<JobStatus.QUEUED: 'queued'>, True)
        >>> claim = store.claim("worker-1", lease_seconds=30)
        >>> claim.job.id == job.id, store.get("key_a", job.id).status
        (True, <JobStatus.RUNNING: 'running'>)
        >>> store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result={"conditions": []})
        True
        >>> store.get("key_a", job.id).status, store.get("key_b", job.id)  # another owner sees nothing
        (<JobStatus.SUCCEEDED: 'succeeded'>, None)
        >>> db.dispose()
    """

    def __init__(self, db: Database) -> None:
        self.db = db
        self.registry = WorkerRegistry(db)
        self.metrics = QueueMetrics(db)
        self.sweeps = SweepTasks(db)
        self._polled = DecodedJobs()  # the rows get_with_result_json read lately, decoded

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
        max_pending: int | None = None,
    ) -> tuple[Job, bool]:
        """Insert a queued job; with an idempotency key, return (the existing job, False) when
        this owner already used the key. The caller compares request_sha256 to tell a retry
        from a conflicting reuse. With max_pending, QuotaExceeded when the owner already has
        that many evaluations queued or running (a retry of an accepted one is not refused)."""
        for _ in range(2):
            try:
                with self.db.write() as conn:
                    if idempotency_key is not None:
                        found = conn.execute(
                            select(jobs).where(
                                jobs.c.owner == owner, jobs.c.idempotency_key == idempotency_key, TOP_LEVEL
                            )
                        ).first()
                        if found is not None:
                            return job_of(found), False
                    if max_pending is not None:
                        self._check_pending(conn, owner, max_pending)
                    row = conn.execute(
                        insert(jobs)
                        .values(**new_row(owner, payload, max_attempts))
                        .values(
                            idempotency_key=idempotency_key,
                            request_sha256=request_sha256,
                            estimated_seconds=estimated_seconds,
                        )
                        .returning(*jobs.c)
                    ).one()
                    return job_of(row), True
            except IntegrityError:
                # PostgreSQL: a concurrent request with the same key won the insert; the loop's
                # second pass finds its row. (SQLite serialises writers, so cannot get here.)
                if idempotency_key is None:
                    raise
        raise RuntimeError("idempotency key conflict did not resolve")  # pragma: no cover

    @staticmethod
    def _check_pending(conn: Connection, owner: str, limit: int) -> None:
        if conn.dialect.name == "postgresql":
            # Held to the end of this transaction: the owner's next submission counts after
            # this one's insert, so concurrent requests cannot all slip under the limit.
            conn.execute(select(func.pg_advisory_xact_lock(func.hashtext("harvest.quota:" + owner))))
        pending = conn.execute(
            select(func.count())
            .select_from(jobs)
            .where(jobs.c.owner == owner, jobs.c.status.in_(UNFINISHED), TOP_LEVEL)
        ).scalar_one()
        if pending >= limit:
            raise QuotaExceeded(pending, limit)

    def get(self, owner: str, job_id: str) -> Job | None:
        row = self.db.fetch_one(GET_JOB, {"owner": owner, "id": job_id})  # the driver's cursor: the hottest read
        return None if row is None else job_from(row, TEXT_DECODE)

    def get_with_result_json(self, owner: str, job_id: str, *, inline: bool = False) -> tuple[Job, str | None] | None:
        """The job (its `result` None) and its report as the JSON text stored (None if none),
        for a reader that validates it from text (the API's GET: cheaper than decoding it to
        Python first). `inline`: read on the caller's thread or raise WouldWait (Database.fetch_one)."""
        row = self.db.fetch_one(GET_JOB, {"owner": owner, "id": job_id}, inline=inline)
        if row is None:
            return None
        result = row.pop("result")
        # None is stored as JSON null (the column's type writes it so), not as SQL NULL.
        return self._polled.job(row), None if result is None or result == "null" else result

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
        is then None, whatever its status. A sweep's tasks are not listed (its evaluation is)."""
        query = select(*(c for c in jobs.c if with_result or c is not jobs.c.result)).where(
            jobs.c.owner == owner, TOP_LEVEL
        )
        if status is not None:
            query = query.where(jobs.c.status == status.value)
        if policy_id is not None:
            query = query.where(jobs.c.policy_id == policy_id)
        if before is not None:
            query = query.where(jobs.c.id < before)
        with self.db.read() as conn:
            rows = conn.execute(query.order_by(jobs.c.id.desc()).limit(limit)).all()
        return [job_of(r) for r in rows]

    def request_cancel(self, owner: str, job_id: str) -> Job | None:
        """A queued job is cancelled at once; a running one is flagged, and its worker, which
        polls the flag through its heartbeat, stops it. Finished jobs are left as they are. A
        sweep's tasks are cancelled with it: queued ones at once, running ones by their workers;
        the sweep is cancelled when the last has stopped."""
        with self.db.write() as conn:
            row = conn.execute(
                cancel_where(and_(jobs.c.owner == owner, jobs.c.id == job_id, TOP_LEVEL)).returning(*jobs.c)
            ).first()
            if row is None:
                return None
            if row.tasks is not None and row.status == RUNNING and row.lease_token is None:
                settle(conn, [job_id])  # cancels its queued tasks; the running ones stop by heartbeat
                row = conn.execute(select(jobs).where(jobs.c.id == job_id)).one()
        return job_of(row)

    # -- the worker side -------------------------------------------------------------------

    def claim(self, worker_id: str, lease_seconds: float) -> Claim | None:
        """Atomically take the next queued job (fair across owners: next_queued), or None."""
        # A cheap read first: idle workers polling must not queue up on SQLite's write lock.
        with self.db.read() as conn:
            if conn.execute(select(jobs.c.id).where(jobs.c.status == QUEUED).limit(1)).first() is None:
                return None
        token = secrets.token_hex(16)
        with self.db.write() as conn:
            row = conn.execute(claim_next(worker_id, token, lease_seconds)).first()
        return None if row is None else Claim(job=job_of(row), lease_token=token)

    def heartbeat(self, job_id: str, token: str, lease_seconds: float) -> Lease:
        """Renew the lease; a lost lease means another attempt owns the job now. A sweep's task
        is asked to stop when its sweep was asked to, or failed."""
        with self.db.write() as conn:
            row = conn.execute(renew_lease(job_id, token, lease_seconds)).first()
            if row is None:
                return Lease(held=False, cancel_requested=False)
            stop = bool(row.cancel_requested)
            if row.parent_id is not None and not stop:
                stop = (
                    conn.execute(
                        select(jobs.c.id).where(
                            jobs.c.id == row.parent_id,
                            or_(jobs.c.cancel_requested, jobs.c.status.in_((FAILED, CANCELLED))),
                        )
                    ).first()
                    is not None
                )
        return Lease(True, stop)

    def set_progress(self, job_id: str, token: str, fraction: float) -> bool:
        """A task's progress also moves its sweep's: the mean over the sweep's tasks."""
        fraction = min(1.0, max(0.0, float(fraction)))
        with self.db.write() as conn:
            row = conn.execute(record_progress(job_id, token, fraction)).first()
            if row is not None and row.parent_id is not None:
                sum_progress(conn, row.parent_id)
            return row is not None

    def finish(
        self,
        job_id: str,
        token: str,
        status: JobStatus,
        *,
        result: ReportText | dict[str, Any] | None = None,
        error: str | None = None,
    ) -> bool:
        """Write the outcome if this attempt still holds the lease; False when it lost it.

        A ReportText is stored as its text, tagged with its format (the API then returns it
        without validating it again); a dict (a sweep's task, a test's stand-in) as JSON."""
        if not status.terminal:
            raise ValueError(f"finish needs a terminal status, not {status}")
        values: dict[str, Any] = {"status": status.value, "error": error, "finished_at": epoch_now()}
        if isinstance(result, ReportText):
            values["result"], values["result_format"] = JSONText(result.text), result.format
            values["gate_passed"] = result.gate_passed
        else:
            gate = (result or {}).get("gate")
            values["result"], values["result_format"] = result, None
            values["gate_passed"] = bool(gate["passed"]) if isinstance(gate, dict) and "passed" in gate else None
        if status is JobStatus.SUCCEEDED:
            values["progress"] = 1.0
        with self.db.write() as conn:
            rows = conn.execute(record_outcome(job_id, token, values)).all()
            settle(conn, (r.parent_id for r in rows))
            return len(rows) == 1

    def retry_or_fail(self, job_id: str, token: str, error: str) -> JobStatus | None:
        """An attempt failed for a reason that may not recur: queue it again, or fail it once it
        has used max_attempts. None when the lease was already lost."""
        with self.db.write() as conn:
            row = conn.execute(end_attempt(held(job_id, token), counted=True, error=error)).first()
            if row is not None:
                settle(conn, [row.parent_id])
        return None if row is None else JobStatus(row.status)

    def release(self, job_id: str, token: str) -> bool:
        """Give a job back unfinished (the worker is shutting down): the attempt does not count."""
        with self.db.write() as conn:
            rows = conn.execute(end_attempt(held(job_id, token), counted=False, attempts=jobs.c.attempts - 1)).all()
            settle(conn, (r.parent_id for r in rows))
            return len(rows) == 1

    def reclaim_expired(self) -> int:
        """Running jobs whose lease lapsed (their worker died or hung): queue them again, or
        fail them when that was their last attempt, or cancel them when that was asked."""
        expired = and_(jobs.c.status == RUNNING, jobs.c.lease_expires_at < epoch_now())
        with self.db.read() as conn:
            if conn.execute(select(jobs.c.id).where(expired).limit(1)).first() is None:
                return 0
        return self._reclaim(expired, "lease expired")

    def release_dead_worker(self, worker_id: str, why: str) -> int:
        """The jobs of a worker known to be dead (its supervisor saw it exit), reclaimed at once
        instead of a lease later. Fenced like a lease: only the attempts that worker holds
        (worker ids are unique per process), so a job another worker has claimed since is
        left alone."""
        return self._reclaim(and_(jobs.c.status == RUNNING, jobs.c.worker_id == worker_id), why)

    def _reclaim(self, lost_attempts: Any, why: str) -> int:
        lost = literal("attempt ") + cast(jobs.c.attempts, String) + literal(f" lost its worker ({why})")
        with self.db.write() as conn:
            rows = conn.execute(
                end_attempt(
                    lost_attempts,
                    counted=True,
                    error=case((jobs.c.cancel_requested, jobs.c.error), else_=lost),
                    reclaims=jobs.c.reclaims + 1,
                )
            ).all()
            settle(conn, (r.parent_id for r in rows))
            return len(rows)
