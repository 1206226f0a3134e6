"""/healthz (the process answers), /readyz (the database answers; how many workers are alive),
/metrics (Prometheus, behind HARVEST_METRICS_TOKEN). Outside /v1; the first two need no token and
reveal no one's data."""

from __future__ import annotations

import shutil
from pathlib import Path

from fastapi import APIRouter, Response
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from harvest_wire.schemas import Health, Readiness
from service import metrics
from service.deps import MetricsAccess, Services, ServicesDep
from service.errors import Problem, problem_responses

router = APIRouter(tags=["health"])


@router.get("/healthz", name="healthz", response_model=Health)
async def healthz() -> Health:
    return Health(status="ok")


@router.get("/readyz", name="readyz", response_model=Readiness, responses=problem_responses(503))
def readyz(services: ServicesDep) -> Readiness:
    try:
        services.db.ping()
        live = services.store.registry.live(within_seconds=services.settings.lease_seconds)
    except SQLAlchemyError as exc:
        raise Problem(503, f"database unreachable: {type(exc).__name__}") from None
    full = storage_short_of_space(services)
    if full is not None:
        raise Problem(503, full)
    return Readiness(status="ready", database="ok", live_workers=live)


def local_storage(services: Services) -> list[Path]:
    """The folders this process writes to itself: a SQLite database's, and the blob folder
    with HARVEST_BLOB_STORE=filesystem (a PostgreSQL server's disk is its own to watch)."""
    folders = []
    url = make_url(services.db.url)
    if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:":
        folders.append(Path(url.database).parent)
    if services.settings.blob_store == "filesystem":
        folders.append(Path(services.settings.data_dir))
    return folders


def storage_short_of_space(services: Services) -> str | None:
    """Why this process cannot take writes (a filesystem with less than min_free_bytes
    free), or None: writes would fail, so the node should get no traffic until space is freed."""
    need = services.settings.min_free_bytes
    for folder in local_storage(services):
        try:
            free = shutil.disk_usage(folder).free
        except OSError:
            continue  # not there yet (created at the first write): nothing is full
        if free < need:
            return f"storage full: {free} bytes free where the server writes, under the {need} it needs"
    return None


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
