"""GET /v1/evaluations/{id}/junit: the gate's checks as JUnit XML, the same bytes as
`harvest evaluate --junit` writes for the same report, so a CI job needs no converter."""

from __future__ import annotations

from fastapi import APIRouter, Response

from harvest_core.evaluation.junit import junit_xml
from service.deps import CurrentOwner, ServicesDep
from service.errors import Problem, problem_responses
from service.routes.common import not_found, well_formed
from workers.jobs import JobStatus

router = APIRouter(prefix="/v1/evaluations", tags=["evaluations"], responses=problem_responses(401, 404, 409, 422))

JUNIT_MEDIA_TYPE = "application/xml"


@router.get(
    "/{evaluation_id}/junit",
    name="get_evaluation_junit",
    response_class=Response,
    responses={
        200: {
            "description": "JUnit XML: one testcase per gate check, a failure for each that did not pass",
            "content": {JUNIT_MEDIA_TYPE: {"schema": {"type": "string"}}},
        }
    },
)
def get_evaluation_junit(evaluation_id: str, owner: CurrentOwner, services: ServicesDep) -> Response:
    """The gate verdict as JUnit XML; 409 until the job has succeeded, or when it has no gate."""
    job = services.store.get(owner, evaluation_id) if well_formed(evaluation_id) else None
    if job is None:
        raise not_found("evaluation", evaluation_id)
    if job.status is not JobStatus.SUCCEEDED or job.result is None:
        raise Problem(409, f"evaluation {job.id} is {job.status.value}: JUnit exists once it has succeeded")
    if job.result.get("gate") is None:
        raise Problem(409, f"evaluation {job.id} was run without a gate: there are no checks to write as JUnit")
    headers = {"Content-Disposition": f'attachment; filename="{job.id}-junit.xml"'}
    return Response(junit_xml(job.result), media_type=JUNIT_MEDIA_TYPE, headers=headers)
