"""The queue's tables, in SQLAlchemy Core, the one style of the codebase's tables. The service's
own tables (service.tables) share this MetaData, so one Alembic history (service/migrations)
creates everything, while the workers never import the service."""

from __future__ import annotations

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    Column,
    Float,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
)

metadata = MetaData(
    naming_convention={
        "ix": "ix_%(table_name)s_%(column_0_N_name)s",
        "uq": "uq_%(table_name)s_%(column_0_N_name)s",
        "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
        "pk": "pk_%(table_name)s",
    }
)

# One row per evaluation job; the API's "evaluation" resource is this row. Times are seconds
# since the epoch by the database's clock (harvest_store.db.epoch_now).
jobs = Table(
    "jobs",
    metadata,
    Column("id", String(40), primary_key=True),  # time-sortable: lists page by id
    Column("owner", String(40), nullable=False),
    Column("status", String(16), nullable=False),
    Column("payload", JSON, nullable=False),
    Column("policy_id", String(40), nullable=False),  # copied out of payload for the list filter
    Column("idempotency_key", String(255), nullable=True),
    Column("request_sha256", String(64), nullable=True),
    Column("progress", Float, nullable=False, default=0.0),
    Column("result", JSON, nullable=True),
    # harvest_core.evaluation.report.report_format() when `result` is the text `Report` serialised (the API
    # returns it as it is); NULL for results stored otherwise (before it, a sweep's tasks).
    Column("result_format", String(64), nullable=True),
    # The report's gate verdict, copied out of `result` when a job succeeds (metrics).
    Column("gate_passed", Boolean, nullable=True),
    Column("error", Text, nullable=True),
    Column("attempts", Integer, nullable=False, default=0),
    # Attempts taken back from a worker that died or stalled (metrics: harvest_job_reclaims).
    Column("reclaims", Integer, nullable=False, default=0, server_default="0"),
    Column("max_attempts", Integer, nullable=False),
    Column("cancel_requested", Boolean, nullable=False, default=False),
    # The fence: a fresh random token per attempt; only its holder may write progress or result.
    Column("lease_token", String(64), nullable=True),
    Column("lease_expires_at", Float, nullable=True),
    Column("worker_id", String(128), nullable=True),
    Column("created_at", Float, nullable=False),
    Column("started_at", Float, nullable=True),
    Column("finished_at", Float, nullable=True),
    # The cost model's estimate at submission (harvest_core.evaluation.cost), CPU seconds: the job's ETA.
    Column("estimated_seconds", Float, nullable=True),
    # A sweep split into child tasks (workers.sweep): each child names its evaluation here, and
    # the evaluation holds the number of its children in `tasks` (NULL: an ordinary job).
    Column("parent_id", String(40), nullable=True),
    Column("tasks", Integer, nullable=True),
    # The claim's place in the order of all claims (1, 2, ...; concurrent claims on PostgreSQL
    # may share one): fair claims serve first the owner whose latest claim is oldest.
    Column("claim_seq", BigInteger, nullable=True),
    UniqueConstraint("owner", "idempotency_key"),
    Index(None, "status", "id"),  # claim: the queued jobs
    Index(None, "owner", "id"),  # list and get, always by owner
    Index(None, "owner", "status"),  # the per-owner quota on unfinished jobs
    Index(None, "owner", "claim_seq"),  # fair claims: when each owner was last served
    Index(None, "claim_seq"),  # the latest claim
    Index(None, "status", "lease_expires_at"),  # reclaim
    Index(None, "parent_id"),  # a sweep's tasks
)

# One row per live worker process, renewed by its heartbeat; /readyz counts recent ones.
worker_heartbeats = Table(
    "worker_heartbeats",
    metadata,
    Column("id", String(128), primary_key=True),
    Column("hostname", String(255), nullable=False),
    Column("pid", Integer, nullable=False),
    Column("started_at", Float, nullable=False),
    Column("heartbeat_at", Float, nullable=False),
    Column("current_job", String(40), nullable=True),
)

# Uploaded policy files, by content (sha256 of the bytes): the default blob store
# (harvest_store.blobs.DatabaseBlobs), so that workers on other machines need only the database.
policy_blobs = Table(
    "policy_blobs",
    metadata,
    Column("sha256", String(64), primary_key=True),
    Column("data", LargeBinary, nullable=False),  # BLOB on SQLite, bytea on PostgreSQL
    Column("size_bytes", Integer, nullable=False),
    Column("created_at", Float, nullable=False),
)

# Which job stored which per-episode blob (workers.episodes): a blob is content-addressed and may
# serve several jobs and owners, so each owner's storage quota (service.quotas) counts its own
# distinct entries, and a job's entries can be told apart from every other's. One row per job and
# entry: a retried attempt or a rerun of the same job writes none twice.
episode_blobs = Table(
    "episode_blobs",
    metadata,
    Column("job_id", String(40), primary_key=True),
    Column("sha256", String(64), primary_key=True),
    Column("owner", String(40), nullable=False),
    Column("size_bytes", Integer, nullable=False),
    Column("created_at", Float, nullable=False),
    Index(None, "owner", "sha256"),  # the quota: an owner's distinct entries
)
