"""/healthz (the process answers), /readyz (the database answers; how many workers are alive),
/metrics (Prometheus, behind HARVEST_METRICS_TOKEN). Outside /v1; the first two need no token and
reveal no one's data."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy.exc import SQLAlchemyError

from harvest_wire.schemas import Health, Readiness
from service import metrics
from service.deps import MetricsAccess, ServicesDep
from service.errors import Problem, problem_responses

router = APIRouter(tags=["health"])


@router.get("/healthz", name="healthz", response_model=Health)
async def healthz() -> Health:
    return Health(status="ok")


@router.get("/readyz", name="readyz", response_model=Readiness, responses=problem_responses(503))
def readyz(services: ServicesDep) -> Readiness:
    try:
        services.db.ping()
        live = services.store.live_workers(within_seconds=services.settings.lease_seconds)
    except SQLAlchemyError as exc:
        raise Problem(503, f"database unreachable: {type(exc).__name__}") from None
    return Readiness(status="ready", database="ok", live_workers=live)


@router.get(
    "/metrics",
    name="metrics",
    response_class=Response,
    dependencies=[MetricsAccess],
    responses={
        200: {
            "content": {metrics.CONTENT_TYPE: {"schema": {"type": "string"}}},
            "description": "Prometheus text format",
        },
        **problem_responses(401, 404, 503),
    },
)
def prometheus_metrics(services: ServicesDep) -> Response:
    """Prometheus metrics; needs `Authorization: Bearer HARVEST_METRICS_TOKEN` (off without one)."""
    try:
        text = services.metrics.render()
    except SQLAlchemyError as exc:
        raise Problem(503, f"database unreachable: {type(exc).__name__}") from None
    return Response(text, media_type=metrics.CONTENT_TYPE)
