"""Per-owner quotas (fair sharing between API keys): unfinished evaluations, counted by the job
store when it accepts one (workers.store.QuotaExceeded), and stored bytes, the uploaded policy
files, stored scenarios and the evaluations' per-episode outcomes (workers.episodes) of one owner,
counted here. Over either: 429 Too Many Requests with
Retry-After and an RFC 9457 problem.

Stored bytes are counted before a write and not under a lock, so concurrent uploads of one
owner may overshoot the quota by what they carry; the job quota is exact (see workers.store)."""

from __future__ import annotations

from sqlalchemy import Text, cast, func, select

from harvest_store.tables import episode_blobs
from service.deps import Services
from service.errors import Problem
from service.tables import policies, scenarios
from workers.store import QuotaExceeded


def stored_bytes(services: Services, owner: str) -> int:
    """The owner's policy files (their sizes), scenarios (their stored JSON's length: ASCII,
    so characters are bytes) and per-episode entries (their sizes, each distinct entry once:
    the jobs, attempts and sweep tasks that wrote the same one share it)."""
    distinct_episodes = (
        select(episode_blobs.c.sha256, episode_blobs.c.size_bytes)
        .where(episode_blobs.c.owner == owner)
        .distinct()
        .subquery()
    )
    with services.db.read() as conn:
        files = conn.scalar(select(func.coalesce(func.sum(policies.c.size_bytes), 0)).where(policies.c.owner == owner))
        bodies = conn.scalar(
            select(func.coalesce(func.sum(func.length(cast(scenarios.c.body, Text))), 0)).where(
                scenarios.c.owner == owner
            )
        )
        episodes = conn.scalar(select(func.coalesce(func.sum(distinct_episodes.c.size_bytes), 0)))
    return int(files or 0) + int(bodies or 0) + int(episodes or 0)


def check_storage(services: Services, owner: str, adding: int) -> None:
    """429 when storing `adding` more bytes would put the owner over HARVEST_MAX_STORED_BYTES_PER_OWNER."""
    limit = services.settings.max_stored_bytes_per_owner
    used = stored_bytes(services, owner)
    if used + adding > limit:
        raise _over_quota(
            f"storing {adding} more bytes would put this API key over its quota of {limit} stored bytes "
            f"(policies, scenarios and evaluations' per-episode outcomes; {used} used): "
            "ask this server's operator for more (HARVEST_MAX_STORED_BYTES_PER_OWNER)",
            services,
        )


def pending_jobs_problem(exc: QuotaExceeded, services: Services) -> Problem:
    return _over_quota(
        f"this API key has {exc.pending} evaluations queued or running, its quota is {exc.limit} "
        "(HARVEST_MAX_PENDING_JOBS_PER_OWNER): wait for some to finish, or cancel some",
        services,
    )


def _over_quota(detail: str, services: Services) -> Problem:
    return Problem(429, detail, headers={"Retry-After": str(services.settings.quota_retry_after_seconds)})
