"""What a job is: its status, the payload it carries, and the row as the store returns it."""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self in TERMINAL


TERMINAL = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})


class JobPayload(BaseModel):
    """Everything a worker needs to run an evaluation, resolved when the job was accepted.

    The scenario is embedded (it is small and a preset may change between versions); the policy
    is referenced by its sha256, the name of its blob under HARVEST_DATA_DIR."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: dict[str, Any]
    scenario_ref: str
    scenario_sha256: str
    policy_id: str
    policy_sha256: str
    attacks: list[str] = Field(default_factory=list)
    epsilons: list[float] = Field(default_factory=list)
    episodes: int
    seed: int
    gate: dict[str, Any] | None = None
    attack_settings: dict[str, dict[str, Any]] | None = None
    radius: dict[str, Any] | None = None


@dataclass(frozen=True, slots=True)
class Job:
    id: str
    owner: str
    status: JobStatus
    payload: JobPayload
    progress: float
    result: dict[str, Any] | None
    error: str | None
    attempts: int
    max_attempts: int
    cancel_requested: bool
    idempotency_key: str | None
    request_sha256: str | None
    worker_id: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None


@dataclass(frozen=True, slots=True)
class Claim:
    """A job a worker holds: the token fences every write it makes for this attempt."""

    job: Job
    lease_token: str


def sortable_id(prefix: str) -> str:
    """prefix + 12 hex digits of milliseconds + 12 random hex digits: ids sort by creation time,
    so lists page by id, and no two API processes collide."""
    return f"{prefix}{time.time_ns() // 1_000_000:012x}{secrets.token_hex(6)}"


def new_job_id() -> str:
    return sortable_id("ev_")
