"""GET /v1/evaluations/{id}/episodes.csv: the per-episode outcomes of an evaluation's conditions
(all of them, or those `attack` and `epsilon` pick) as CSV, read from where the worker kept them
beside the report (workers.episodes); the report itself carries only their summaries (SPEC §7).
The columns are harvest_core.evaluation.episodes.COLUMNS, the same as `harvest evaluate
--episodes-csv` writes."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from harvest_core.evaluation.episodes import COLUMNS, EpisodeTable
from harvest_wire.report import condition_label
from service.deps import CurrentOwner, Services, ServicesDep
from service.errors import Problem, field_error, problem_responses
from service.routes.common import not_found, well_formed
from workers.episodes import BlobMissing, stored_episodes
from workers.jobs import JobStatus

router = APIRouter(prefix="/v1/evaluations", tags=["evaluations"], responses=problem_responses(401, 404, 409, 422))

CSV_MEDIA_TYPE = "text/csv; charset=utf-8"

AttackQuery = Annotated[
    str | None,
    Query(min_length=1, max_length=64, pattern=r"^[a-z][a-z0-9_-]*$", description="only this attack's conditions"),
]
EpsilonQuery = Annotated[
    float | None, Query(ge=0, le=1e6, description="only the conditions at this epsilon (nominal: attack none, 0)")
]


def episode_tables(
    services: Services, owner: str, evaluation_id: str, attack: str | None = None, epsilon: float | None = None
) -> tuple[str, list[EpisodeTable]]:
    """The evaluation's id and the stored tables of the conditions asked for, in the report's
    order (the dashboard's download reads them through this too).

    Raises:
        Problem: 404 for an unknown evaluation, a condition it does not have or episodes not
            kept; 409 until it has succeeded; 422 for a non-finite epsilon."""
    if epsilon is not None and not math.isfinite(epsilon):
        raise Problem(422, "epsilon must be finite", errors=[field_error(["query", "epsilon"], "must be finite")])
    job = services.store.get(owner, evaluation_id) if well_formed(evaluation_id) else None
    if job is None:
        raise not_found("evaluation", evaluation_id)
    if job.status is not JobStatus.SUCCEEDED or job.result is None:
        raise Problem(409, f"evaluation {job.id} is {job.status.value}: its episodes exist once it has succeeded")
    report: dict[str, Any] = job.result
    conditions = [
        c
        for c in report["conditions"]
        if (attack is None or c["attack"] == attack) and (epsilon is None or c["epsilon"] == epsilon)
    ]
    if not conditions:
        asked = ", ".join(f"{k}={v}" for k, v in (("attack", attack), ("epsilon", epsilon)) if v is not None)
        known = "; ".join(condition_label(c["attack"], c["epsilon"]) for c in report["conditions"])
        raise Problem(404, f"evaluation {job.id} has no condition with {asked}; its conditions: {known}")
    try:
        return job.id, [stored_episodes(services.blobs, report, c) for c in conditions]
    except BlobMissing:
        raise Problem(
            404,
            f"evaluation {job.id} has no per-episode outcomes stored: it ran before workers kept them, or on a "
            "worker whose blob store this server does not share (run it again to get them)",
        ) from None


def csv_chunks(tables: list[EpisodeTable]) -> Iterator[str]:
    """The CSV a condition at a time (a large evaluation's is tens of megabytes)."""
    yield ",".join(COLUMNS) + "\n"
    for table in tables:
        yield "".join(",".join(row) + "\n" for row in table.rows())


@router.get(
    "/{evaluation_id}/episodes.csv",
    name="get_evaluation_episodes",
    response_class=StreamingResponse,
    responses={
        200: {
            "description": "CSV, one row per episode: " + ", ".join(COLUMNS),
            "content": {"text/csv": {"schema": {"type": "string"}}},
        }
    },
)
async def get_evaluation_episodes(
    evaluation_id: str,
    owner: CurrentOwner,
    services: ServicesDep,
    attack: AttackQuery = None,
    epsilon: EpsilonQuery = None,
) -> StreamingResponse:
    """Per-episode ECTs (and completion, steps, hover and travel time) of every condition, or of
    those `attack` and `epsilon` pick; 409 until the evaluation has succeeded."""
    found_id, tables = await run_in_threadpool(episode_tables, services, owner, evaluation_id, attack, epsilon)
    headers = {"Content-Disposition": f'attachment; filename="{found_id}-episodes.csv"'}
    return StreamingResponse(csv_chunks(tables), media_type=CSV_MEDIA_TYPE, headers=headers)
