"""Service settings, from HARVEST_* environment variables (see DatabaseSettings for the shared
ones: HARVEST_DATABASE_URL, HARVEST_DATA_DIR, HARVEST_LEASE_SECONDS)."""

from __future__ import annotations

from pydantic import Field, SecretStr

from harvest_core.evaluation.limits import MAX_EPSILON, MAX_EPSILONS
from harvest_store.config import DatabaseSettings

MiB = 2**20


class Settings(DatabaseSettings):
    max_upload_bytes: int = Field(default=16 * MiB, gt=0, description="largest policy file accepted")
    max_json_bytes: int = Field(default=1 * MiB, gt=0, description="largest JSON request body")
    # A request's whole body must arrive within this long of its headers (408 otherwise), so a
    # client that declares more than it sends cannot hold a connection. 16 MiB in 60 s is a
    # client slower than 2.2 Mbit/s.
    body_timeout_seconds: float = Field(default=60.0, gt=0)
    # Headers must arrive within this long of a connection's first byte (service.server); the
    # same bound belongs in the reverse proxy (docs/service.md).
    header_timeout_seconds: float = Field(default=10.0, gt=0)
    # Open connections `harvest serve` keeps; one more closes the longest-idle (service.server).
    max_connections: int = Field(default=1000, ge=1)
    # /readyz says 503 while a filesystem this process writes (SQLite's, the blob folder) has
    # less free than this: writes there are about to fail with "storage full" (507).
    min_free_bytes: int = Field(default=64 * MiB, ge=0)
    # What one scenario or evaluation may ask for; beyond these a request is a 422, because one
    # tenant's job must not occupy a worker for hours or exhaust its memory.
    max_agents: int = Field(default=16, ge=1)
    max_targets: int = Field(default=64, ge=1)
    max_steps: int = Field(default=10_000, ge=1)
    max_episodes: int = Field(default=10_000, ge=1)
    max_epsilons: int = Field(default=MAX_EPSILONS, ge=1)  # the CLI's too (harvest_core.evaluation.limits)
    max_epsilon: float = Field(default=MAX_EPSILON, gt=0)
    # The one bound on what an evaluation may cost: the cost model's estimate (harvest_core.evaluation.cost,
    # CPU seconds on the machine it was calibrated on) of everything it asks for (conditions,
    # episodes, steps, agents, targets, the policy's size, attack training, certificates,
    # radius, reference). Half the workers' default HARVEST_JOB_TIMEOUT_SECONDS (3600): room
    # for the estimate's error (within 30 % on the calibration machine) and a busier worker.
    max_estimated_seconds: float = Field(
        default=1800.0, gt=0, description="largest estimated CPU seconds of one evaluation"
    )
    max_attempts: int = Field(default=3, ge=1)
    # Fair sharing between API keys (docs/service.md): claims already take turns across owners;
    # these bound what one owner may hold. Over either, a 429 with Retry-After.
    max_pending_jobs_per_owner: int = Field(
        default=1000, ge=1, description="evaluations one API key may have queued or running"
    )
    max_stored_bytes_per_owner: int = Field(
        default=1024 * MiB,
        ge=1,
        description="bytes of uploaded policies, stored scenarios and per-episode outcomes one API key may keep",
    )
    # What a 429 over a quota tells the client to wait before trying again.
    quota_retry_after_seconds: int = Field(default=60, ge=1)
    # Alembic upgrade when the app starts (`harvest db upgrade` does the same by hand).
    migrate_on_start: bool = True
    # How long a verified token is remembered (so revocation takes up to this long); 0 = off.
    auth_cache_seconds: float = Field(default=2.0, ge=0)
    # The bearer token of /metrics (which shows every owner's job counts); unset, it is off.
    metrics_token: SecretStr | None = Field(default=None, min_length=16)
    # Seconds a client is told to wait (Retry-After) before polling a job again.
    poll_after_seconds: int = Field(default=1, ge=1)
