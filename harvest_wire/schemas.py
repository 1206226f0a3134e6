"""Request and response bodies. A resource's response is XPublic (ScenarioPublic, PresetPublic,
PolicyPublic, EvaluationPublic, and EvaluationSummary, as lists show evaluations); the only
request body defined here is EvaluationCreate, since a scenario is posted as the Scenario itself
(harvest_wire.scenario) and a policy as a multipart file. Page wraps a list; Health and Readiness
are the probes'. JobStatus is an evaluation's status. service.views builds the views of a
stored job.

Limits that depend on settings (max episodes...) are checked in the routes, not here, so that
the OpenAPI document does not change with the environment it is exported in."""

from __future__ import annotations

import json
from datetime import datetime
from enum import StrEnum
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema, field_validator

from harvest_wire.policy import PolicyManifest
from harvest_wire.report import MAX_SEED, Report
from harvest_wire.scenario import Scenario, json_integer
from harvest_wire.specs import GateSpec, RadiusSpec

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


# Free-form objects (gate, attack settings) are a few levels deep; deeper is refused before
# anything walks them recursively.
MAX_JSON_DEPTH = 16


def _depth(value: Any) -> int:
    """How deeply objects and arrays nest in `value` (0 for a scalar), counted without
    recursion and only up to MAX_JSON_DEPTH + 1."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if not isinstance(item, dict | list):
            continue
        deepest = max(deepest, depth)
        if depth > MAX_JSON_DEPTH:
            break
        stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def _strict_json(value: Any) -> Any:
    if value is not None:
        if _depth(value) > MAX_JSON_DEPTH:
            raise ValueError(f"nested more than {MAX_JSON_DEPTH} levels deep")
        # Python's json reads 1e999 as inf; it must not reach a report or PostgreSQL's json type.
        try:
            json.dumps(value, allow_nan=False)
        except ValueError:
            raise ValueError("numbers must be finite") from None
    return value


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


class ScenarioPublic(BaseModel):
    id: str
    sha256: str = Field(description="sha256 of the scenario's canonical JSON (SPEC §7)")
    scenario: Scenario
    created_at: datetime


class PresetPublic(BaseModel):
    name: str
    ref: str = Field(description="what to put in an evaluation's `scenario`: preset:NAME")
    sha256: str
    scenario: Scenario


class PolicyPublic(BaseModel):
    id: str
    sha256: str = Field(description="sha256 of the uploaded file's bytes")
    manifest: PolicyManifest
    size_bytes: int
    filename: str | None
    name: str | None = Field(
        default=None, description="the policy's name tag, set at upload (the dashboard's history groups by it)"
    )
    version: str | None = Field(default=None, description="the policy's version tag within its name, set at upload")
    created_at: datetime


# GateSpec has no nested models, so its schema inlines without $defs; absent fields take the
# defaults it shows.
_GATE_SCHEMA: dict[str, Any] = {"anyOf": [GateSpec.model_json_schema(), {"type": "null"}]}

Verdict = Literal["passed", "failed", "none"]


def verdict_of(status: JobStatus, gate_passed: bool | None) -> Verdict:
    """The job's verdict: the gate's, once the job has succeeded with a gate; "none" when no
    gate was asked for or there is no report (queued, running, failed, cancelled)."""
    if status is not JobStatus.SUCCEEDED or gate_passed is None:
        return "none"
    return "passed" if gate_passed else "failed"


class EvaluationCreate(BaseModel):
    """SPEC §9: the conditions are nominal plus every attack at every epsilon.

    Strict JSON types: an integer where a number is expected is taken, and a number without a
    fraction where an integer is (`5.0` is 5, as JSON Schema's `integer` has it), but nothing
    else is converted (`true` is not 1, `"5"` is not 5, `5.5` is not an integer). The same
    holds inside `gate` and `attack_settings`."""

    model_config = ConfigDict(extra="forbid", strict=True)

    scenario: str = Field(max_length=200, description="a scenario id, or preset:NAME")
    policy: str = Field(max_length=200, description="a policy id")
    attacks: list[str] = Field(
        default_factory=list, max_length=16, json_schema_extra={"uniqueItems": True}, description="each at most once"
    )
    epsilons: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] = Field(
        default_factory=list,
        max_length=256,
        json_schema_extra={"uniqueItems": True},
        description="each at most once (-0.0 is 0.0)",
    )
    attack_epsilons: dict[str, list[Annotated[float, Field(ge=0, allow_inf_nan=False)]]] | None = Field(
        default=None,
        description="per attack name, its own epsilons instead of `epsilons` (each must mean something for it: "
        "delay counts whole steps >= 1, dropout a probability below 1, environment-* a relative half-width below 1, "
        "failure a fraction in (0, 1]); only for attacks listed in `attacks`",
    )
    episodes: int = Field(default=100, ge=1)
    seed: int = Field(
        default=0, ge=0, le=MAX_SEED, description="an integer from 0 to 2**63 - 1; same seed, same report"
    )
    # Checked strictly in the route (so that each bad field is named); documented as the
    # GateSpec it must be, so that a generated client knows its fields.
    gate: Annotated[dict[str, Any] | None, WithJsonSchema(_GATE_SCHEMA)] = Field(
        default=None,
        description="thresholds for a pass/fail verdict in the report: max_degradation (above -1), min_completion_rate "
        "(0 to 1), max_ect (above 0), max_optimality_gap (needs reference), max_certified_action_shift, use_ci_bound "
        "(boolean); at most 16 levels deep",
    )
    attack_settings: dict[str, dict[str, Any]] | None = Field(
        default=None,
        description="per attack name, that attack's settings (see its documentation); "
        "only for attacks listed in `attacks`",
    )
    reference: bool = Field(
        default=False,
        description="add the report's `reference` block (SPEC §7): lower bound, best known ECT (a plan computed once "
        "per scenario sha256 and cached), optimality gap; needed by the gate's max_optimality_gap",
    )
    certify_ect: bool = Field(
        default=False,
        description="add SPEC §6c's certified worst-case ECT: certified_ect_max on every observation condition and "
        "the report's `certified_ect` block (brackets per epsilon, certified completion radius); needed by the gate's "
        "max_certified_ect",
    )

    radius: RadiusSpec | None = Field(
        default=None,
        description="also bisect epsilon under radius.attack for the largest at which the gate (or the default gate) "
        "still passes; the report's robustness_radius, with the certified radius when a shift bound is known",
    )

    baseline: str | None = Field(
        default=None,
        max_length=200,
        description="champion against challenger: a succeeded evaluation id of this key; the policy is evaluated on "
        "its scenario, seed, episodes, conditions and attack settings (any given must equal them; leave them out to "
        "take them), and the report gains a `baseline` block (both columns, the deltas) for the gate's "
        "max_relative_increase and max_worse_conditions",
    )

    _finite = field_validator("gate", "attack_settings")(_strict_json)
    _integers = field_validator("episodes", "seed", mode="before")(json_integer)

    @field_validator("epsilons")
    @classmethod
    def _positive_zero(cls, epsilons: list[float]) -> list[float]:
        return [e + 0.0 for e in epsilons]  # -0.0 is 0.0, and is shown as 0.0

    @field_validator("attacks")
    @classmethod
    def _short_names(cls, names: list[str]) -> list[str]:
        if any(len(n) > 64 for n in names):
            raise ValueError("attack names are at most 64 characters")
        return names


class EvaluationCheck(BaseModel):
    """POST /v1/evaluations/check: the request passed every check a submission passes."""

    request: EvaluationCreate = Field(description="the request as it would run (a baseline's conditions filled in)")
    estimated_seconds: float | None = Field(
        description="the cost model's estimate, CPU seconds of one worker; null when checked without a policy"
    )
    parts: dict[str, float] | None = Field(description="the estimate by part, seconds; null without a policy")


class EvaluationSummary(BaseModel):
    """An evaluation as lists show it: everything but the report, which can be large
    (sample trajectories); GET /v1/evaluations/{id} returns it."""

    id: str
    status: JobStatus
    progress: float = Field(ge=0, le=1)
    has_result: bool = Field(
        description="the report is ready (status succeeded): GET /v1/evaluations/{id} returns it in `result`"
    )
    verdict: Verdict = Field(
        description="the gate's verdict: passed or failed once succeeded with a gate; none without a gate or before "
        "success "
        "(a failed gate is a succeeded job with verdict failed)"
    )
    error: str | None = Field(description="why it failed, or why the last attempt did")
    scenario: str
    scenario_sha256: str
    policy: str
    policy_sha256: str
    attacks: list[str]
    epsilons: list[float]
    episodes: int
    seed: int
    gate: GateSpec | None = Field(description="the gate asked for, its defaults filled in")
    reference: bool = Field(default=False, description="the report has a `reference` block")
    certify_ect: bool = Field(default=False, description="the report has the certified worst-case ECT (SPEC §6c)")
    attempts: int
    max_attempts: int
    cancel_requested: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    estimated_seconds: float | None = Field(
        default=None,
        description="the cost model's estimate at submission, CPU seconds of one worker (every episode running to "
        "max_steps: "
        "an upper bound for policies that finish earlier); null for jobs submitted before the cost model",
    )
    eta_seconds: float | None = Field(
        default=None,
        description="seconds still to run: the estimate while queued; while running, from progress and the time since "
        "it started (the estimate minus that time before any progress); 0 once succeeded; null once failed or "
        "cancelled",
    )


class EvaluationPublic(EvaluationSummary):
    """An evaluation with its report."""

    result: Report | None = Field(description="the SPEC §7 report once succeeded")


T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    items: list[T]
    next_cursor: str | None = Field(description="pass as `cursor` for the next page; null on the last")


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    status: str
    database: str
    live_workers: int = Field(description="workers whose heartbeat is recent (within one lease)")
