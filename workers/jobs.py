"""What a job is: its status, the payload it carries, and the row as the store returns it."""

from __future__ import annotations

import secrets
import threading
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
    is referenced by its sha256, the name of its blob in the blob store (workers.blobs)."""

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
    reference: bool = False  # add the report's reference block (planned once per scenario, cached)
    radius: dict[str, Any] | None = None
    # harvest_core.evaluation.baseline.Baseline as JSON: resolved at submission, so the worker
    # needs no other job.
    baseline: dict[str, Any] | None = None


@dataclass(frozen=True, slots=True)
class Job:
    """A row of workers.tables.jobs as the store returns it: each field is the column of that
    name (the store's mapper is derived from these fields, and a test holds them to the table);
    columns only the store reads (the lease, the claim's order) are left out."""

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
    estimated_seconds: float | None = None  # the cost model's estimate at submission
    parent_id: str | None = None  # set on a sweep's child task: its evaluation's id
    tasks: int | None = None  # set on an evaluation split into that many child tasks
    gate_passed: bool | None = None  # the report's gate verdict, copied out of `result`
    # harvest_core.evaluation.report.report_format() when `result` is stored as Report serialises it
    result_format: str | None = None


@dataclass(frozen=True, slots=True)
class Claim:
    """A job a worker holds: the token fences every write it makes for this attempt."""

    job: Job
    lease_token: str


_last_micros = 0
_id_lock = threading.Lock()
_CLOCK_DIGITS, _RANDOM_BYTES = 14, 5
# What sortable_id makes (prefixes are 2 to 4 lowercase letters and "_"): anything else is no
# id of ours, so the service answers 404 without a query.
ID_PATTERN = rf"^[a-z]{{2,4}}_[0-9a-f]{{{_CLOCK_DIGITS + 2 * _RANDOM_BYTES}}}$"


def sortable_id(prefix: str) -> str:
    """prefix + 14 hex digits of microseconds + 10 random hex digits.

    Ids sort by creation, so lists page by id and claims (oldest id first) are first-in,
    first-out. Within a process they strictly increase: the clock part is at least one more
    than the last id's, so two ids made in the same tick (or after the clock stepped back)
    still sort in the order they were made; a random tail keeps processes from colliding.
    Ids of the earlier format (12 hex digits of milliseconds) sort before every one of these."""
    global _last_micros
    with _id_lock:
        _last_micros = max(time.time_ns() // 1_000, _last_micros + 1)
        micros = _last_micros
    return f"{prefix}{micros:0{_CLOCK_DIGITS}x}{secrets.token_hex(_RANDOM_BYTES)}"


def new_job_id() -> str:
    return sortable_id("ev_")


@dataclass(frozen=True, slots=True)
class ReportText:
    """A report as `harvest_core.evaluation.report.Report` serialised it, for JobStore.finish to store as it
    is, tagged with `format` (report_format()): the worker builds it (workers.worker.report_text),
    so that the store need not import the core's models."""

    text: str
    format: str
    gate_passed: bool | None
