"""POST/GET /v1/scenarios: scenarios validated by harvest_core, stored with their sha256."""

from __future__ import annotations

import json
import time
from typing import Any

from fastapi import APIRouter, Response
from sqlalchemy import Row

from harvest_core.sim.scenario import Scenario, scenario_sha256
from harvest_store.ids import sortable_id
from harvest_wire.schemas import ScenarioPublic
from service.config import Settings
from service.deps import CurrentOwner, ServicesDep
from service.errors import Problem, field_error, problem_responses
from service.json_body import JSONRoute
from service.quotas import check_storage
from service.routes.owned import add_list_and_get
from service.tables import insert_row, scenarios
from service.views import timestamp

router = APIRouter(
    prefix="/v1/scenarios", tags=["scenarios"], responses=problem_responses(401, 422), route_class=JSONRoute
)


def check_limits(scenario: Scenario, settings: Settings, loc: list[str | int]) -> None:
    """Size limits of this deployment (HARVEST_MAX_AGENTS, _TARGETS, _STEPS)."""
    errors = []
    for name, value, limit in (
        ("agents", scenario.n_agents, settings.max_agents),
        ("targets", scenario.n_targets, settings.max_targets),
        ("max_steps", scenario.max_steps, settings.max_steps),
    ):
        if value > limit:
            errors.append(
                field_error([*loc, name], f"{value} is over this server's limit of {limit}", "limit_exceeded")
            )
    if errors:
        raise Problem(422, "scenario too large: " + "; ".join(f"{e.field}: {e.msg}" for e in errors), errors=errors)


def _public(row: Row[Any]) -> ScenarioPublic:
    return ScenarioPublic(
        id=row.id, sha256=row.sha256, scenario=Scenario.model_validate(row.body), created_at=timestamp(row.created_at)
    )


@router.post(
    "",
    status_code=201,
    name="create_scenario",
    response_model=ScenarioPublic,
    responses=problem_responses(413, 415, 429),
)
def create_scenario(
    scenario: Scenario, owner: CurrentOwner, services: ServicesDep, response: Response
) -> ScenarioPublic:
    """Store a scenario (SPEC §1); the body is validated by harvest_core's Scenario model."""
    check_limits(scenario, services.settings, ["body"])
    body = scenario.model_dump(mode="json")
    check_storage(services, owner, len(json.dumps(body)))  # as the JSON column stores it
    values = {
        "id": sortable_id("sc_"),
        "owner": owner,
        "sha256": scenario_sha256(scenario),
        "body": body,
        "created_at": time.time(),
    }
    row = insert_row(services.db, scenarios, values)
    response.headers["Location"] = f"/v1/scenarios/{row.id}"
    return _public(row)


find_scenario = add_list_and_get(router, scenarios, "scenario", "scenarios", _public, ScenarioPublic)
