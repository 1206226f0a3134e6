"""Settings a worker reads from HARVEST_* environment variables, beyond the database's own
(harvest_store.config.DatabaseSettings, which the service extends with its limits too); a worker
started on another machine needs nothing but these."""

from __future__ import annotations

from pydantic import Field

from harvest_store.config import DatabaseSettings


class WorkerSettings(DatabaseSettings):
    # How often an idle worker looks for work; also bounds the latency a job sees in the queue.
    poll_seconds: float = Field(default=0.25, gt=0)
    # On SIGTERM a running job gets this long to finish; then it is asked to stop (through
    # should_cancel) and released to the queue, for another worker to run from the start.
    grace_seconds: float = Field(default=20.0, ge=0)
    # One attempt's wall-clock limit: past it the job is asked to stop and fails (a rerun
    # would run over just the same).
    job_timeout_seconds: float = Field(default=3600.0, gt=0)
    # Set by the supervisor (workers.supervisor), which then knows whose job to release when
    # this process dies; a worker started by hand makes up its own.
    worker_id: str | None = Field(default=None, max_length=128)
    # When an evaluation is split into child tasks that any worker may run (workers.sweep, one
    # rule; docs/service.md "One sweep across many workers"). Automatically, when more than one
    # worker is live and the cost model's estimate is at least this many seconds per task: each
    # task adds ~0.06 s (SQLite) to 0.12 s (PostgreSQL) of claim, policy read and nominal rerun,
    # so at 2 s the overhead stays within ~3-6 % of the work. inf: never automatically.
    fanout_min_task_seconds: float = Field(default=2.0, ge=0)
    # An explicit override of that rule: N >= 1 splits every evaluation of at least
    # max(N, 2) conditions, whatever its estimate and however many workers are live (also the
    # only rule for jobs that carry no estimate). 0 (the default): the
    # automatic rule alone.
    fanout_min_conditions: int = Field(default=0, ge=0)
