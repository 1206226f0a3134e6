"""/v1/evaluations (SPEC §9): submit (202 + Location), poll, list, cancel.

A submission is checked here as far as it can be without running it (references, sizes and
the cost model's estimate, attack names and epsilons, attack settings, the gate, the policy against the
scenario and the request) so that a bad request is a 422 naming its field now rather than a
failed job later; then it becomes a queued row in the job store."""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any, NamedTuple

from fastapi import APIRouter, Header, Query, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import Row

from harvest_core.evaluation.baseline import Baseline, baseline_of_report, request_of
from harvest_core.evaluation.cost import Estimate, describe, estimate_request
from harvest_core.evaluation.limits import limit_problems
from harvest_core.evaluation.request import CheckedRequest, check_agents, check_request
from harvest_core.policies.bundle import PolicyBundle
from harvest_core.sim.scenario import Scenario, scenario_sha256
from harvest_store.blobs import BlobMissing
from harvest_store.db import WouldWait
from harvest_wire.schemas import EvaluationCheck, EvaluationCreate, EvaluationPublic, EvaluationSummary, Page
from service.caller_route import CallerRoute
from service.config import Settings
from service.deps import AuthenticatedCaller, CurrentOwner, Services, ServicesDep
from service.errors import Problem, core_errors_at, field_error, problem_responses
from service.json_body import JSONRoute
from service.quotas import pending_jobs_problem
from service.routes.common import Cursor, Limit, not_found, paginate, well_formed
from service.routes.policies import find_policy
from service.routes.presets import preset_or_404
from service.routes.scenarios import check_limits, find_scenario
from service.verdicts import gate_passed
from service.views import public_json_of, public_of, summary_of
from workers.jobs import Job, JobPayload, JobStatus
from workers.reference_cache import reference_key
from workers.store import QuotaExceeded

router = APIRouter(
    prefix="/v1/evaluations", tags=["evaluations"], responses=problem_responses(401, 422), route_class=JSONRoute
)

IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=255,
        description="a retry with the same key and body returns the same job; another body is a 422",
    ),
]


def _resolve_scenario(services: Services, owner: str, ref: str) -> tuple[Scenario, str]:
    preset = preset_or_404(ref, "body", "scenario")
    if preset is not None:
        return preset, ref
    row = find_scenario(services, owner, ref)
    if row is None:
        raise not_found("scenario", ref)
    return Scenario.model_validate(row.body), row.id


def _check_limits(body: EvaluationCreate, s: Settings) -> None:
    errors = []
    if body.episodes > s.max_episodes:
        errors.append(
            field_error(
                ["body", "episodes"],
                f"{body.episodes} is over this server's limit of {s.max_episodes}",
                "limit_exceeded",
            )
        )
    problems = limit_problems(
        body.epsilons, max_epsilon=s.max_epsilon, max_epsilons=s.max_epsilons, whose="this server's"
    )
    errors += [field_error(["body", *loc], msg, "limit_exceeded") for loc, msg in problems]
    for name, own in (body.attack_epsilons or {}).items():
        if len(own) > s.max_epsilons:
            errors.append(
                field_error(
                    ["body", "attack_epsilons", name],
                    f"{len(own)} epsilons is over this server's limit of {s.max_epsilons}",
                    "limit_exceeded",
                )
            )
        # A delay counts whole steps (bounded by its own check), not a distance.
        errors += [
            field_error(
                ["body", "attack_epsilons", name, i],
                f"{e} is over this server's limit of {s.max_epsilon}",
                "limit_exceeded",
            )
            for i, e in enumerate(own)
            if name != "delay" and e > s.max_epsilon
        ]
    if errors:
        raise Problem(
            422, "request over this server's limits: " + "; ".join(f"{e.field}: {e.msg}" for e in errors), errors=errors
        )


def _estimate(
    checked: CheckedRequest, body: EvaluationCreate, scenario: Scenario, bundle: PolicyBundle, services: Services
) -> Estimate:
    """The cost model's estimate (harvest_core.evaluation.cost) of the request; over
    HARVEST_MAX_ESTIMATED_SECONDS it is a 422 naming the estimate and what to reduce."""
    limit = services.settings.max_estimated_seconds
    found, parts = estimate_request(
        scenario,
        checked,
        bundle,
        body.episodes,
        reference=body.reference,
        reference_cached=body.reference and _reference_cached(services, scenario),
    )
    if found.seconds > limit:
        msg, where = describe(found, limit, parts)
        raise Problem(422, f"evaluation too large: {msg}", errors=[field_error(where, msg, "limit_exceeded")])
    return found


def _reference_cached(services: Services, scenario: Scenario) -> bool:
    """Whether the reference plan is in the cache already (then it costs nothing)."""
    try:
        services.blobs.get(reference_key(scenario_sha256(scenario)))
    except BlobMissing:
        return False
    return True


def _request_sha256(body: EvaluationCreate) -> str:
    fields = body.model_dump(mode="json")
    for name in ("reference", "certify_ect", "baseline"):  # so that requests from before the field keep their digest
        if not fields[name]:
            del fields[name]
    canonical = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def _against_baseline(
    services: Services, owner: str, body: EvaluationCreate, scenario: Scenario
) -> tuple[Baseline, EvaluationCreate]:
    """The baseline evaluation's Baseline, and the body made its request (its seed, episodes,
    conditions and settings; a field given that differs is a 422 naming it)."""
    ref = body.baseline or ""
    job = services.store.get(owner, ref) if well_formed(ref) else None
    if job is None:
        raise not_found("evaluation", ref)
    if job.status is not JobStatus.SUCCEEDED or job.result is None:
        msg = f"evaluation {ref} is {job.status.value}: a baseline must have succeeded"
        raise Problem(422, msg, errors=[field_error(["body", "baseline"], msg, "value_error")])
    given = body.model_fields_set
    with core_errors_at("body"):
        baseline = baseline_of_report(job.result, f"evaluation {ref}")
        request = request_of(
            baseline,
            scenario_sha256(scenario),
            attacks=body.attacks,
            epsilons=body.epsilons,
            seed=body.seed if "seed" in given else None,
            episodes=body.episodes if "episodes" in given else None,
            attack_settings=body.attack_settings,
        )
    return baseline, body.model_copy(update=request)


def _job_headers(response: Response, job: Job, services: Services) -> None:
    response.headers["Location"] = f"/v1/evaluations/{job.id}"
    if not job.status.terminal:
        response.headers["Retry-After"] = str(services.settings.poll_after_seconds)


class Accepted(NamedTuple):
    """A request checked as far as it can be without running it, and what it resolved to."""

    body: EvaluationCreate  # with a baseline: the baseline's seed, episodes, conditions and settings
    scenario: Scenario
    scenario_ref: str
    baseline: Baseline | None
    policy: Row[Any] | None  # the policies row; None: the check was asked without a policy
    estimate: Estimate | None


def _accept(body: EvaluationCreate, owner: str, services: Services, *, policy_needed: bool = True) -> Accepted:
    """Every check a submission passes before it is queued (422/404 naming the field); the
    check route asks it with no policy (body.policy empty), then the policy's checks and the
    estimate are left out."""
    baseline = None
    if body.baseline is not None:  # first: it decides the rest of the request
        baseline, body = _against_baseline(services, owner, body, _resolve_scenario(services, owner, body.scenario)[0])
    _check_limits(body, services.settings)
    radius = None if body.radius is None else body.radius.model_dump()
    with core_errors_at("body"):
        # The core checks the whole request in one pass (its models are strict, as this
        # API is) and names the field of the first problem.
        checked = check_request(
            body.attacks,
            body.epsilons,
            body.attack_settings,
            body.gate,
            radius=radius,
            reference=body.reference,
            baseline=baseline is not None,
            attack_epsilons=body.attack_epsilons,
            certify_ect=body.certify_ect,
        )
    scenario, scenario_ref = _resolve_scenario(services, owner, body.scenario)
    with core_errors_at("body"):
        # failure needs two agents, and `components` "agent:J" an agent of this scenario (J < M).
        check_agents(body.attacks, body.attack_settings, scenario.n_agents)
    check_limits(scenario, services.settings, ["body", "scenario"])
    if not policy_needed and not body.policy:
        return Accepted(body, scenario, scenario_ref, baseline, None, None)
    policy = find_policy(services, owner, body.policy)
    if policy is None:
        raise not_found("policy", body.policy)
    bundle = services.bundle(policy.sha256)  # 503 when this server cannot read it
    with core_errors_at("body", "policy"):
        # What depends on the policy itself: its sizes against the scenario's, and what the
        # request asks of it (divergence "kl" needs the bundle's log_std).
        bundle.check_scenario(scenario)
        checked.check_policy(bundle)
    return Accepted(
        body, scenario, scenario_ref, baseline, policy, _estimate(checked, body, scenario, bundle, services)
    )


@router.post(
    "/check",
    name="check_evaluation",
    response_model=EvaluationCheck,
    responses=problem_responses(404, 413, 415, 503),
)
def check_evaluation(body: EvaluationCreate, owner: CurrentOwner, services: ServicesDep) -> EvaluationCheck:
    """Every check of a submission, nothing queued: 200 with the request as it would run (a
    baseline's conditions filled in) and the cost model's estimate, or the 4xx the submission
    would get. With `policy` empty, the checks that need no policy (so a client can check before
    it uploads one) and no estimate."""
    accepted = _accept(body, owner, services, policy_needed=False)
    found = accepted.estimate
    return EvaluationCheck(
        request=accepted.body,
        estimated_seconds=None if found is None else found.seconds,
        parts=None if found is None else found.parts,
    )


@router.post(
    "",
    status_code=202,
    name="create_evaluation",
    response_model=EvaluationPublic,
    responses=problem_responses(404, 413, 415, 429, 503),
)
def create_evaluation(
    body: EvaluationCreate,
    owner: CurrentOwner,
    services: ServicesDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> EvaluationPublic:
    """Queue an evaluation; poll the Location it returns."""
    body, scenario, scenario_ref, baseline, policy, found = _accept(body, owner, services)
    assert policy is not None and found is not None
    estimated = found.seconds
    payload = JobPayload(
        scenario=scenario.model_dump(mode="json"),
        scenario_ref=scenario_ref,
        scenario_sha256=scenario_sha256(scenario),
        policy_id=policy.id,
        policy_sha256=policy.sha256,
        attacks=body.attacks,
        epsilons=body.epsilons,
        episodes=body.episodes,
        seed=body.seed,
        gate=body.gate,
        attack_settings=body.attack_settings,
        attack_epsilons=body.attack_epsilons,
        reference=body.reference,
        certify_ect=body.certify_ect,
        radius=None if body.radius is None else body.radius.model_dump(mode="json"),
        baseline=None if baseline is None else baseline.model_dump(mode="json"),
    )
    digest = _request_sha256(body)
    try:
        job, created = services.store.enqueue(
            owner=owner,
            payload=payload,
            max_attempts=services.settings.max_attempts,
            idempotency_key=idempotency_key,
            request_sha256=digest,
            max_pending=services.settings.max_pending_jobs_per_owner,
            estimated_seconds=estimated,
        )
    except QuotaExceeded as exc:
        raise pending_jobs_problem(exc, services) from None
    if not created and job.request_sha256 != digest:
        raise Problem(
            422,
            f"Idempotency-Key {idempotency_key!r} was used for another request body ({job.id}); "
            "use a new key for a new request",
            errors=[field_error(["header", "Idempotency-Key"], "reused with a different body", "idempotency_conflict")],
        )
    _job_headers(response, job, services)
    return public_of(job)


@router.get("", name="list_evaluations", response_model=Page[EvaluationSummary])
def list_evaluations(
    owner: CurrentOwner,
    services: ServicesDep,
    status: Annotated[JobStatus | None, Query(description="only jobs in this status")] = None,
    policy: Annotated[str | None, Query(max_length=64, description="only jobs of this policy id")] = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> Page[EvaluationSummary]:
    """This key's evaluations, newest first, without their reports (`has_result` says which
    have one: GET /v1/evaluations/{id} returns it)."""

    def fetch(before: str | None, n: int) -> list[Job]:
        if policy is not None and not well_formed(policy):
            return []  # no such policy: nothing to list
        return services.store.list(owner, status=status, policy_id=policy, before=before, limit=n, with_result=False)

    jobs, next_cursor = paginate(fetch, limit, cursor)
    passed = gate_passed(services.db, owner, jobs)
    return Page[EvaluationSummary](items=[summary_of(j, passed.get(j.id)) for j in jobs], next_cursor=next_cursor)


async def get_evaluation(evaluation_id: str, caller: AuthenticatedCaller) -> Response:
    """The job: status, progress, and the report (`result`) once it has succeeded."""
    # Async, to spare the most polled route the threadpool hop (the largest part of its cost
    # over a bare route, docs/benchmarks.md, API): the read runs on the event loop only where it
    # cannot wait (SQLite, one indexed row, its own connection: Database.fetch_one(inline=True)),
    # and in a thread otherwise (PostgreSQL's network round trip, the connection busy).
    if not well_formed(evaluation_id):
        raise not_found("evaluation", evaluation_id)
    services, owner = caller.services, caller.owner
    try:
        found = services.store.get_with_result_json(owner, evaluation_id, inline=True)
    except WouldWait:
        found = await run_in_threadpool(services.store.get_with_result_json, owner, evaluation_id)
    if found is None:
        raise not_found("evaluation", evaluation_id)
    job, result_json = found
    headers = None if job.status.terminal else {"Retry-After": str(services.settings.poll_after_seconds)}
    return public_json(public_json_of(job, result_json), headers)


# Declared with add_api_route for its route class: its parameters are read directly (CallerRoute).
router.add_api_route(
    "/{evaluation_id}",
    get_evaluation,
    methods=["GET"],
    name="get_evaluation",
    response_model=EvaluationPublic,
    responses=problem_responses(404),
    route_class_override=CallerRoute,
)


def public_json(body: str, headers: dict[str, str] | None = None) -> Response:
    """`body`, JSON serialised once by pydantic (EvaluationPublic.json_of). Returned as a
    Response, FastAPI skips its response_model pass (validate the model again, dump it to
    Python, json.dumps that), which on the most polled route cost more than the rest of the
    request (docs/benchmarks.md, API); the route keeps response_model for the OpenAPI document,
    and the body is the same JSON."""
    return Response(body, media_type="application/json", headers=headers)


@router.post(
    "/{evaluation_id}/cancel",
    name="cancel_evaluation",
    response_model=EvaluationPublic,
    responses={
        202: {"description": "running: its worker has been asked to stop", "model": EvaluationPublic},
        **problem_responses(404, 409),
    },
)
def cancel_evaluation(
    evaluation_id: str, owner: CurrentOwner, services: ServicesDep, response: Response
) -> EvaluationPublic:
    """Cancel: a queued job at once (200); a running one is stopped by its worker (202)."""
    job = services.store.request_cancel(owner, evaluation_id) if well_formed(evaluation_id) else None
    if job is None:
        raise not_found("evaluation", evaluation_id)
    if job.status in (JobStatus.SUCCEEDED, JobStatus.FAILED):
        raise Problem(409, f"evaluation {job.id} has already {job.status.value}; there is nothing to cancel")
    if job.status is JobStatus.RUNNING:
        response.status_code = 202
        _job_headers(response, job, services)
    return public_of(job)
