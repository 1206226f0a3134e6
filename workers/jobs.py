"""What a job is: its status, the payload it carries, and the row as the store returns it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from harvest_wire.schemas import TERMINAL as TERMINAL
from harvest_wire.schemas import JobStatus as JobStatus


class JobPayload(BaseModel):
    """Everything a worker needs to run an evaluation, resolved when the job was accepted.

    The scenario is embedded (it is small and a preset may change between versions); the policy
    is referenced by its sha256, the name of its blob in the blob store (harvest_store.blobs)."""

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
    attack_epsilons: dict[str, list[float]] | None = None  # an attack's own epsilons (SPEC §6b meanings)
    reference: bool = False  # add the report's reference block (planned once per scenario, cached)
    certify_ect: bool = False  # add SPEC §6c's certified worst-case ECT
    radius: dict[str, Any] | None = None
    # harvest_core.evaluation.baseline.Baseline as JSON: resolved at submission, so the worker
    # needs no other job.
    baseline: dict[str, Any] | None = None


@dataclass(frozen=True, slots=True)
class Job:
    """A row of harvest_store.tables.jobs as the store returns it: each field is the column of that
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


@dataclass(frozen=True, slots=True)
class ReportText:
    """A report as `harvest_core.evaluation.report.Report` serialised it, for JobStore.finish to store as it
    is, tagged with `format` (report_format()): the worker builds it (workers.worker.report_text),
    so that the store need not import the core's models."""

    text: str
    format: str
    gate_passed: bool | None
